"""Sweeps: every combination of a template's parameters, on local processes or a Dask
cluster, into one hive-partitioned dataset per table; a failed run is recorded and the others
go on; runs killed halfway resume bit for bit; a finished sweep is skipped."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import polars as pl
import pyarrow.parquet as pq
import pytest

import asm_rs
from asm_rs import scene as S
from asm_rs.scene import tomllib
from test_runner import assert_tables_identical

TEMPLATE = S.Scene(
    system=S.System(dim=2, n=32, seed=1),
    ensemble=S.EnsembleSpec(kind="pressure", pressure=100.0),
    prepare=S.Prepare(equilibration_strain=0.02),
    run=S.RunSpec(strain=0.1, chunk=0.01, checkpoint_every=0.02, flush_rows=10),
    observables=S.Observables(
        collisions=S.Collisions(every=1, response=True, pre_state=True),
        timeseries=S.TimeSeries(interval=0.01),
    ),
)
VARY = {"p": [30.0, 100.0], "seed": [1, 2]}
TABLES = ("collisions", "timeseries")


def tables_of(out, partition):
    return {t: pq.read_table(out / t / partition) for t in TABLES}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Each run of the sweep made alone with run_scene."""
    root = tmp_path_factory.mktemp("alone")
    out = {}
    for p in VARY["p"]:
        for seed in VARY["seed"]:
            scene = TEMPLATE.with_changes(ensemble={"pressure": p}, system={"seed": seed})
            d = asm_rs.run_scene(scene, root / f"{p}-{seed}")
            out[f"p={p!r}/seed={seed}"] = {t: pq.read_table(d / t) for t in TABLES}
    return out


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "s"
    summary = asm_rs.sweep(TEMPLATE, VARY, out, processes=2)
    return out, summary


def test_local_sweep_writes_one_hive_dataset_per_table(local_sweep, reference):
    out, summary = local_sweep
    rows = summary.to_pylist()
    assert [(r["p"], r["seed"]) for r in rows] == [(30.0, 1), (30.0, 2), (100.0, 1), (100.0, 2)]
    assert all(r["state"] == "done" and r["strain"] == pytest.approx(0.1) and not r["skipped"] for r in rows)
    # each run equals the same scene run alone, bit for bit
    for partition, alone in reference.items():
        assert_tables_identical(alone, tables_of(out, partition))
    # polars (lazily) and pandas read a table of every run, with the partitions as columns
    lf = asm_rs.scan(out, "collisions")
    counts = lf.group_by("p", "seed").agg(pl.len()).sort("p", "seed").collect()
    assert counts["len"].to_list() == [r["collisions"] for r in rows]
    assert counts.schema["p"] == pl.Float64
    df = pl.scan_parquet(out / "timeseries", hive_partitioning=True).collect()
    assert set(df["p"].unique().to_list()) == {30.0, 100.0}
    pdf = pd.read_parquet(out / "collisions")
    assert len(pdf) == sum(r["collisions"] for r in rows)
    # every file carries its own run's scene and the version
    md = pq.ParquetFile(next((out / "collisions" / "p=30.0" / "seed=2").glob("*.parquet"))).schema_arrow.metadata
    scene = json.loads(md[b"asm_rs.scene"])
    assert scene["ensemble"]["pressure"] == 30.0 and scene["system"]["seed"] == 2
    assert md[b"asm_rs.version"].decode() == asm_rs.__version__
    # the sweep's status and each run folder
    status = json.loads((out / "status.json").read_text())
    assert [s["partition"] for s in status] == ["p=30.0/seed=1", "p=30.0/seed=2", "p=100.0/seed=1", "p=100.0/seed=2"]
    assert asm_rs.info(out / "runs" / "p=100.0" / "seed=1")["rows"]["collisions"] == rows[2]["collisions"]


def test_sweep_again_skips_finished_runs(local_sweep):
    out, _ = local_sweep
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.parquet")}
    again = asm_rs.sweep(TEMPLATE, VARY, out)
    assert all(r["skipped"] and r["state"] == "done" for r in again.to_pylist())
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.parquet")} == before
    # another sweep in the same folder is refused
    with pytest.raises(asm_rs.InputError, match="another sweep"):
        asm_rs.sweep(TEMPLATE, {"p": [30.0]}, out)


def test_a_sweep_with_longer_runs_extends_them_bit_for_bit(tmp_path):
    """The same sweep with another run.strain (a run length) resumes each finished run from
    its end: its tables are those of runs made that long at once. With more values it makes
    the new runs. Other changes are refused."""
    short, long = TEMPLATE, TEMPLATE.with_changes(run={"strain": 0.2})
    asm_rs.sweep(short, VARY, tmp_path / "s", processes=2)
    # the longer sweep's driver writes its sweep.toml first: until it has extended them, the
    # finished runs are "done, to extend", and not among the finished runs a scan takes
    stored = (tmp_path / "s" / "sweep.toml").read_text()
    (tmp_path / "s" / "sweep.toml").write_text(asm_rs.Sweep.build(long, VARY).to_toml())
    assert {r["state"] for r in asm_rs.sweep_info(tmp_path / "s").to_pylist()} == {"done, to extend"}
    with pytest.raises(asm_rs.InputError, match="no finished run yet"):
        asm_rs.scan(tmp_path / "s", "collisions", finished=True)
    (tmp_path / "s" / "sweep.toml").write_text(stored)  # as before that driver
    again = asm_rs.sweep(long, VARY, tmp_path / "s", processes=2).to_pylist()
    assert all(r["state"] == "done" and not r["skipped"] and r["strain"] == pytest.approx(0.2) for r in again)
    asm_rs.sweep(long, VARY, tmp_path / "direct", processes=2)
    for r in again:
        path = f"p={r['p']!r}/seed={r['seed']}"
        assert_tables_identical(tables_of(tmp_path / "s", path), tables_of(tmp_path / "direct", path))
        st = json.loads((tmp_path / "s" / "runs" / path / "status.json").read_text())
        assert st["resumes"] == [pytest.approx(0.1)]
        assert asm_rs.Scene.load(tmp_path / "s" / "runs" / path / "scene.toml").run.strain == 0.2
    assert (tmp_path / "s" / "sweep.toml").read_text() == (tmp_path / "direct" / "sweep.toml").read_text()
    # and on until each recorded window passes the stationarity test, or to the new strain
    asm_rs.sweep(long.with_changes(run={"strain": 0.3, "stationary": True}), VARY, tmp_path / "s", processes=2)
    for r in asm_rs.sweep_info(tmp_path / "s").to_pylist():
        st = json.loads((tmp_path / "s" / "runs" / f"p={r['p']!r}/seed={r['seed']}" / "status.json").read_text())
        assert r["state"] == "done" and r["recorded_stationary"] is st["recorded_stationarity"]["passed"]
        assert st["recorded_stationarity"]["tests"] >= 1 and (r["recorded_stationary"] or r["strain"] == pytest.approx(0.3))
    # more values: the new runs are made, the finished ones skipped
    grown = asm_rs.sweep(long.with_changes(run={"strain": 0.3, "stationary": True}), {**VARY, "seed": [1, 2, 3]},
                         tmp_path / "s", processes=2).to_pylist()
    assert [(r["seed"], r["skipped"]) for r in grown] == [(1, True), (2, True), (3, False)] * 2
    assert all(r["state"] == "done" for r in grown)
    with pytest.raises(asm_rs.InputError, match=r"another sweep \(its run p=30.0/seed=1 has another scene\); allowed is the "
                                                r"same sweep \(to resume it\), the same with more values or other run "
                                                r"lengths \(run.strain, run.collisions, run.stationary: to extend it\)"):
        asm_rs.sweep(long.with_changes(run={"chunk": 0.02}), VARY, tmp_path / "s")
    with pytest.raises(asm_rs.InputError, match=r"another sweep \(its run p=30.0/seed=3 is not in the new one\)"):
        asm_rs.sweep(long, VARY, tmp_path / "s")
    # on a ladder, an extended rung keeps the start it had from the rung below
    ladder = {"p": [30.0, 100.0]}
    asm_rs.sweep(asm_rs.Sweep.build(short, ladder, ladder="p"), out=tmp_path / "l", processes=2)
    before = pl.read_parquet(tmp_path / "l" / "timeseries" / "p=100.0")
    asm_rs.sweep(asm_rs.Sweep.build(long, ladder, ladder="p"), out=tmp_path / "l", processes=2)
    after = pl.read_parquet(tmp_path / "l" / "timeseries" / "p=100.0")
    assert after.height > before.height and after.head(before.height).equals(before)


def test_thin_keeps_the_last_snapshots_and_the_runs_resume(tmp_path, capsys):
    """asm-rs thin removes each run's snapshot parts before its last K snapshots (snapshots
    and their contacts alike; the analyses read the last N_SNAPSHOTS); the other tables stay,
    a thinned sweep extended is bit for bit the same sweep made that long unthinned, and a run
    in progress keeps the last K up to its checkpoint and every part after it."""
    import inspect

    from asm_rs.cli import main
    from asm_rs.reproduce import N_SNAPSHOTS, last_snapshots

    assert inspect.signature(asm_rs.thin).parameters["snapshots"].default == N_SNAPSHOTS
    scene = TEMPLATE.with_changes(observables={"snapshots": S.Snapshots(interval=0.01)})
    vary = {"p": [30.0, 100.0], "seed": [1]}
    out = tmp_path / "s"
    asm_rs.sweep(scene, vary, out, processes=2)
    strains = {t: pl.read_parquet(out / t, hive_partitioning=True).group_by("p").agg(pl.col("strain").unique().sort())
               for t in ("snapshots", "snapshot_contacts")}
    last = last_snapshots(out, 3)
    collisions = pl.read_parquet(out / "collisions", hive_partitioning=True)
    # one run of the sweep by its folder, then the whole sweep by the CLI
    asm_rs.thin(out / "runs" / "p=30.0" / "seed=1", 3)
    assert pl.read_parquet(out / "snapshots" / "p=30.0")["strain"].n_unique() == 3
    assert pl.read_parquet(out / "snapshots" / "p=100.0")["strain"].n_unique() >= 10
    assert main(["thin", str(out), "--snapshots", "3"]) == 0
    assert "removed" in capsys.readouterr().out
    for t, before in strains.items():
        after = pl.read_parquet(out / t, hive_partitioning=True).group_by("p").agg(pl.col("strain").unique().sort())
        for p in vary["p"]:
            kept = after.filter(pl.col("p") == p)["strain"][0].to_list()
            assert len(before.filter(pl.col("p") == p)["strain"][0]) >= 10
            assert kept == before.filter(pl.col("p") == p)["strain"][0].to_list()[-3:]
    for p, frames in last_snapshots(out, 3).items():
        for (s0, c0), (s1, c1) in zip(last[p], frames, strict=True):
            assert s0.equals(s1) and c0.equals(c1)
    assert pl.read_parquet(out / "collisions", hive_partitioning=True).equals(collisions)
    assert asm_rs.thin(out, 3) == {"parts": 0, "bytes": 0}  # nothing more to remove
    # extended after thinning: the same tables as the longer sweep made unthinned
    longer = scene.with_changes(run={"strain": 0.15})
    asm_rs.sweep(longer, vary, out, processes=2)
    asm_rs.sweep(longer, vary, tmp_path / "direct", processes=2)
    for p in vary["p"]:
        path = f"p={p!r}/seed=1"
        assert_tables_identical(tables_of(out, path), tables_of(tmp_path / "direct", path))
        for t in ("snapshots", "snapshot_contacts"):
            thinned, whole = pl.read_parquet(out / t / path), pl.read_parquet(tmp_path / "direct" / t / path)
            assert thinned["strain"].unique().len() == 3 + 5
            assert thinned.sort("strain", maintain_order=True).equals(
                whole.filter(pl.col("strain").is_in(thinned["strain"].unique().implode())).sort("strain", maintain_order=True))
    # a run in progress: the last snapshots are counted up to its checkpoint, and the parts
    # after it (which a resume from there drops) stay
    run = asm_rs.run_scene(scene, tmp_path / "r")

    def parts(table):
        return sorted((int(p.stem.split("-")[1]), float(pl.read_parquet(p)["strain"].max())) for p in (run / table).glob("part-*.parquet"))

    snaps, contacts = parts("snapshots"), parts("snapshot_contacts")
    assert len(snaps) >= 10
    cut = snaps[len(snaps) // 2]
    with np.load(run / "checkpoint.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["parts"] |= {"snapshots": cut[0], "snapshot_contacts": next(n for n, s in contacts if s >= cut[1])}
    arrays["meta"] = np.asarray(json.dumps(meta))
    np.savez(run / "checkpoint.npz", **arrays)
    asm_rs.thin(run, 3)
    kept = [s for _, s in snaps if s < cut[1]][-3:] + [s for _, s in snaps if s >= cut[1]]
    assert [s for _, s in parts("snapshots")] == kept
    assert sorted({s for _, s in parts("snapshot_contacts")}) == kept
    with pytest.raises(asm_rs.InputError, match=r"invalid snapshots = 0: allowed is an integer >= 1"):
        asm_rs.thin(out, 0)
    with pytest.raises(asm_rs.InputError, match=r"no sweep.toml or scene.toml there"):
        asm_rs.thin(tmp_path)


def test_failed_run_is_recorded_and_the_others_finish(tmp_path):
    # N = 3 cannot carry the pressure: that run fails while preparing
    summary = asm_rs.sweep(TEMPLATE, {"n": [3, 32]}, tmp_path / "s", processes=1).to_pylist()
    assert summary[0]["state"] == "failed" and "UnreachableError" in summary[0]["error"]
    assert summary[1]["state"] == "done" and summary[1]["collisions"] > 0
    st = json.loads((tmp_path / "s" / "runs" / "n=3" / "status.json").read_text())
    assert st["state"] == "failed" and "box_length" in st["error"]
    # running it again retries the failed run (and fails the same way) and skips the other
    again = asm_rs.sweep(TEMPLATE, {"n": [3, 32]}, tmp_path / "s", processes=1).to_pylist()
    assert again[0]["state"] == "failed" and not again[0]["skipped"] and again[1]["skipped"]


def test_cli_sweep_with_workers_killed_halfway(tmp_path, reference):
    """Every worker process is killed (SIGKILL) at strain 0.05 of its run; the sweep restarts
    the pool and each run resumes from its checkpoint, ending as if never interrupted."""
    (tmp_path / "template.toml").write_text(TEMPLATE.to_toml())
    (tmp_path / "sweep.toml").write_text('scene = "template.toml"\n[vary]\np = [30.0, 100.0]\nseed = [1, 2]\n')
    env = dict(os.environ, ASM_RS_TEST_SIGNAL_AT="KILL:0.05")
    cmd = [sys.executable, "-m", "asm_rs", "sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "s"), "--processes", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count(" done ") == 4, r.stdout
    for partition, alone in reference.items():
        assert_tables_identical(alone, tables_of(tmp_path / "s", partition))
        resumes = json.loads((tmp_path / "s" / "runs" / partition / "status.json").read_text())["resumes"]
        # killed (or lost with the pool) before 0.05, then resumed; a resumed run can be lost
        # again with the pool when another run's worker dies, later
        assert resumes and 0.0 <= resumes[0] <= 0.05
    assert "runs 4/4 done" in r.stderr  # the progress line
    r = subprocess.run(cmd + ["-q"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and r.stdout == ""


def _workers_of(pid):
    """The live worker processes that ``pid`` spawned (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return out


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("phase, stop", [("running", "TERM"), ("equilibrating", "TERM"), ("equilibrating", "INT"),
                                         ("equilibrating", "GROUP"), ("running", "INT_IGNORED")])
def test_killed_sweep_stops_its_workers_and_resumes(tmp_path, phase, stop):
    """The sweep's driver is killed (SIGTERM, as a batch system ends a job) while its run
    runs, or while it equilibrates to stationarity: its worker stops the run as at Ctrl-C,
    saving where it is, and exits, instead of running on unseen; the sweep run again resumes
    that run from where it stopped. Killed, the driver starts with SIGINT ignored, as
    `asm-rs sweep ... &` from a script or under `nohup` leaves it and its workers. Sent
    SIGINT alone (not its workers), it passes it on to them and exits with 130 once their
    runs have saved; so it does after Ctrl-C in a terminal, SIGINT to its process group, and
    `kill -INT` when it was started with SIGINT ignored."""
    if phase == "running":
        scene = TEMPLATE.with_changes(run={"strain": 3.0, "checkpoint_every": 1.0})
    else:  # a test that cannot pass (tolerance 1e-9 SE) equilibrates to its strain limit
        scene = TEMPLATE.with_changes(prepare={"equilibration": "stationary", "stationary_window": 0.02,
                                               "stationary_tolerance": 1e-9, "stationary_max_strain": 6.0},
                                      run={"checkpoint_seconds": 0.5})
    (tmp_path / "template.toml").write_text(scene.to_toml())
    (tmp_path / "sweep.toml").write_text('scene = "template.toml"\n[vary]\nseed = [1]\n')
    cmd = [sys.executable, "-m", "asm_rs", "sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "s"), "--processes", "1", "-q"]
    status = tmp_path / "s" / "runs" / "seed=1" / "status.json"
    sigint = signal.SIG_IGN if stop in ("TERM", "INT_IGNORED") else signal.SIG_DFL
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, sigint), start_new_session=stop == "GROUP")
    t0 = time.monotonic()
    while not (status.is_file() and f'"{phase}"' in status.read_text()):
        assert driver.poll() is None
        assert time.monotonic() - t0 < 120
        time.sleep(0.02)
    workers = _workers_of(driver.pid)
    assert len(workers) == 1
    # one driver a sweep folder: a second one is refused while the first runs
    with pytest.raises(asm_rs.InputError, match="another driver is running this sweep"):
        asm_rs.sweep(asm_rs.Sweep.load(tmp_path / "sweep.toml"), out=tmp_path / "s")
    if stop == "GROUP":
        os.killpg(driver.pid, signal.SIGINT)
    else:
        driver.send_signal(getattr(signal, f"SIG{stop.split('_')[0]}"))
    _, err = driver.communicate(timeout=30)
    if stop in ("INT", "GROUP", "INT_IGNORED"):
        assert driver.returncode == 130 and "the same command resumes them" in err and "Traceback" not in err
    t0 = time.monotonic()
    while any(_alive(w) for w in workers):  # the equilibration alone would take ~15 s
        assert time.monotonic() - t0 < 10, "the worker runs on without its driver"
        time.sleep(0.1)
    st = json.loads(status.read_text())
    assert st["state"] == "interrupted"
    if phase == "running":
        assert 0.0 < st["strain"] < 3.0
    else:
        assert st["phase"] == "equilibrating" and 0.0 < st["equilibration_strain"] < 6.0
    stopped = st["strain"] if phase == "running" else st["equilibration_strain"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    st = json.loads(status.read_text())
    assert st["state"] == "done"
    if phase == "running":
        assert st["strain"] == pytest.approx(3.0) and st["resumes"] == [pytest.approx(stopped)]
    else:
        assert st["stationarity"]["passed"] is False and st["stationarity"]["strain"] >= 6.0
        assert st["equilibration_resumes"] == [pytest.approx(stopped, abs=0.02)]


def test_dask_local_cluster_with_a_failing_run_and_a_killed_worker(tmp_path, reference):
    distributed = pytest.importorskip("distributed")
    # the worker process kills itself at strain 0.05 of each run it starts; Dask restarts it
    # and reschedules the task, which resumes the run from its checkpoint
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env={"ASM_RS_TEST_SIGNAL_AT": "KILL:0.05"}) as cluster, \
            distributed.Client(cluster) as client:
        summary = asm_rs.sweep(TEMPLATE, {"p": [30.0, 100.0], "n": [3, 32]}, tmp_path / "s", client=client).to_pylist()
    states = {(r["p"], r["n"]): r["state"] for r in summary}
    assert states == {(30.0, 3): "failed", (30.0, 32): "done", (100.0, 3): "failed", (100.0, 32): "done"}
    for p in (30.0, 100.0):
        alone = reference[f"p={p!r}/seed=1"]
        assert_tables_identical(alone, tables_of(tmp_path / "s", f"p={p!r}/n=32"))
        st = json.loads((tmp_path / "s" / "runs" / f"p={p!r}" / "n=32" / "status.json").read_text())
        assert st["resumes"] == [pytest.approx(0.04)]  # killed at 0.05, resumed from 0.04


@pytest.mark.parametrize("vary, match", [
    ({"q": [1]}, "vary.q"),
    ({"p": []}, "non-empty list"),
    ({"p": [10.0, 10.0]}, "given twice"),
    ({"p": [-1.0]}, r"p = -1.0.*pressure"),
    ({"system.nope": [1]}, "nope"),
    ({"system.sizes": ["a/b"]}, "without '/'"),
])
def test_bad_sweeps_name_what_is_wrong(vary, match, tmp_path):
    with pytest.raises(asm_rs.InputError, match=match):
        asm_rs.sweep(TEMPLATE, vary, tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_sweep_file_round_trip(tmp_path):
    sw = asm_rs.Sweep.build(TEMPLATE, {"p": [30.0, 100.0], "run.strain": [0.05]})
    (tmp_path / "s.toml").write_text(sw.to_toml())
    back = asm_rs.Sweep.load(tmp_path / "s.toml")
    assert back == sw
    assert [r.path for r in back.runs()] == ["p=30.0/run_strain=0.05", "p=100.0/run_strain=0.05"]
    with pytest.raises(asm_rs.InputError, match="exactly one of"):
        asm_rs.Sweep.from_dict({"vary": {"p": [1.0]}})
    # [set] changes the template for every run, without a partition level
    d = {"template": TEMPLATE.to_dict(), "set": {"run.strain": 0.05}, "vary": {"seed": [1, 2]}}
    sw = asm_rs.Sweep.from_dict(d)
    assert [r.path for r in sw.runs()] == ["seed=1", "seed=2"] and sw.template.run.strain == 0.05
    with pytest.raises(asm_rs.InputError, match=r"set.*strain"):
        asm_rs.Sweep.from_dict({**d, "set": {"run.strain": -1.0}})


@pytest.mark.parametrize("name, n_runs", [("quick_2d", 6), ("seed_3d", 5), ("seed_3d_stationary", 20),
                                          ("seed_3d_stationary_n500", 30), ("finite_size_3d", 6)])
def test_example_sweeps_load(name, n_runs):
    root = os.path.join(os.path.dirname(__file__), "..", "examples", "sweeps")
    sw = asm_rs.Sweep.load(os.path.join(root, f"{name}.toml"))
    assert len(sw.runs()) == n_runs


def test_pressure_ladder_starts_each_run_from_the_previous_pressure(tmp_path):
    template = TEMPLATE.with_changes(system={"n": 64})
    summary = asm_rs.sweep(asm_rs.Sweep.build(template, {"seed": [1, 2], "p": [10.0, 100.0, 1000.0]}, ladder="p"),
                           out=tmp_path / "s", processes=2).to_pylist()
    assert all(r["state"] == "done" for r in summary)
    for seed in (1, 2):
        prev = None
        for p in (10.0, 100.0, 1000.0):
            part = f"seed={seed}/p={p!r}"
            scene = asm_rs.Scene.load(tmp_path / "s" / "runs" / part / "scene.toml")
            ts = pl.read_parquet(tmp_path / "s" / "timeseries" / part)
            assert (ts["pressure"] - p).abs().max() <= 1e-8 * p
            if prev is None:
                assert scene.prepare.start_from is None
            else:
                assert scene.prepare.start_from == f"../../{prev[0]}"
                assert ts["phi"][0] > prev[1]  # compressed from the previous pressure's end
            prev = (part, ts["phi"][-1])
    # asm_rs.sweep_info / `asm-rs info DIR`: where each run stands, from its status.json
    info = asm_rs.sweep_info(tmp_path / "s").to_pylist()
    assert [r["start"] for r in info if r["seed"] == 1] == ["compression", "seed=1/p=10.0", "seed=1/p=100.0"]
    for r in info:
        st = json.loads((tmp_path / "s" / "runs" / f"seed={r['seed']}/p={r['p']!r}" / "status.json").read_text())
        assert r["state"] == "done" and r["collisions"] == st["collisions"] and r["strain"] == st["strain"]
        assert r["wall_hours"] == pytest.approx(st["wall_seconds"] / 3600) and r["stationary"] is r["recorded_stationary"] is None
        assert r["cpu_hours"] == pytest.approx(st["cpu_seconds"] / 3600)
    r = subprocess.run([sys.executable, "-m", "asm_rs", "info", str(tmp_path / "s")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "| 2 | 100 | seed=2/p=10.0 | done |" in r.stdout and "6 of 6 runs done" in r.stdout
    # a ladder whose first rung fails does not run the rest
    bad = asm_rs.sweep(asm_rs.Sweep.build(TEMPLATE.with_changes(system={"n": 3}), {"p": [10.0, 100.0]}, ladder="p"),
                       out=tmp_path / "bad", processes=1).to_pylist()
    assert bad[0]["state"] == "failed" and bad[1]["state"] == "failed" and "not run" in bad[1]["error"]
    r = subprocess.run([sys.executable, "-m", "asm_rs", "info", str(tmp_path / "bad")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "| 10 | compression | failed while preparing |" in r.stdout
    with pytest.raises(asm_rs.InputError, match="ladder"):
        asm_rs.Sweep.build(TEMPLATE, {"seed": [1]}, ladder="p")


def test_ladder_stride_runs_chains_side_by_side():
    sw = asm_rs.Sweep.build(TEMPLATE, {"p": [10.0, 30.0, 100.0, 300.0, 1000.0], "seed": [1, 2]}, ladder="p", ladder_stride=2)
    after = {r.path: r.after for r in sw.runs()}
    for seed in (1, 2):
        assert after[f"p=10.0/seed={seed}"] is None and after[f"p=30.0/seed={seed}"] is None
        assert after[f"p=100.0/seed={seed}"] == f"p=10.0/seed={seed}"
        assert after[f"p=300.0/seed={seed}"] == f"p=30.0/seed={seed}"
        assert after[f"p=1000.0/seed={seed}"] == f"p=100.0/seed={seed}"
    again = asm_rs.Sweep.from_dict(tomllib.loads(sw.to_toml()))
    assert again.ladder_stride == 2 and again.to_toml() == sw.to_toml()
    for bad in (0, 1.5, True):
        with pytest.raises(asm_rs.InputError, match="ladder_stride"):
            asm_rs.Sweep.build(TEMPLATE, {"p": [10.0, 30.0]}, ladder="p", ladder_stride=bad)
    with pytest.raises(asm_rs.InputError, match="ladder_stride"):
        asm_rs.Sweep.build(TEMPLATE, {"p": [10.0, 30.0]}, ladder_stride=2)


def test_begun_runs_then_the_longest_ladders_left_go_first(tmp_path):
    # seed 1 has its top pressure left, seed 2 its top two, seed 3 its whole ladder: with two
    # workers, one climbs seed 3's ladder while the other finishes seeds 1 and 2 beside it
    from asm_rs.sweeps import _in_order
    ps = [10.0, 30.0, 100.0, 300.0, 1000.0]
    sw = asm_rs.Sweep.build(TEMPLATE, {"seed": [1, 2, 3], "p": ps}, ladder="p")
    todo = [r for r in sw.runs() if r.partition[0][1] == 3 or r.partition[1][1] >= {1: 1000.0, 2: 300.0}[r.partition[0][1]]]
    order = [r.path for r in _in_order(tmp_path, todo)]
    assert order == ["seed=3/p=10.0", "seed=3/p=30.0", "seed=3/p=100.0", "seed=2/p=300.0", "seed=3/p=300.0",
                     "seed=1/p=1000.0", "seed=2/p=1000.0", "seed=3/p=1000.0"]
    # a run with a state to resume from goes before them all
    (tmp_path / "runs" / "seed=1/p=1000.0").mkdir(parents=True)
    (tmp_path / "runs" / "seed=1/p=1000.0" / "equilibration.npz").write_bytes(b"")
    assert [r.path for r in _in_order(tmp_path, todo)][:2] == ["seed=1/p=1000.0", "seed=3/p=10.0"]
    # side by side chains (ladder_stride) count their own runs; a sweep without a ladder keeps its order
    sw = asm_rs.Sweep.build(TEMPLATE, {"p": ps, "seed": [1]}, ladder="p", ladder_stride=2)
    assert [r.path for r in _in_order(tmp_path / "new", sw.runs())][:2] == ["p=10.0/seed=1", "p=30.0/seed=1"]
    sw = asm_rs.Sweep.build(TEMPLATE, {"seed": [1, 2], "p": ps})
    assert _in_order(tmp_path / "new", sw.runs()) == sw.runs()


def test_along_sets_a_field_for_each_value_of_a_parameter(tmp_path):
    """[along.p] gives each pressure its own value of a field (not a product of runs), reads
    back from the sweep's TOML, and names what is wrong with a bad one. A run that has not
    started may take another scene; a started one may not."""
    from asm_rs.sweeps import _grows

    along = {"p": {"accuracy.step": [1e-4, 1e-5], "prepare.equilibration_integrator": ["events", "steps"],
                   "prepare.equilibration_collisions": [0, 500]}}
    sw = asm_rs.Sweep.build(TEMPLATE, {"p": [30.0, 1000.0], "seed": [1, 2]}, ladder="p", along=along)
    got = {r.path: (r.scene.accuracy.step, r.scene.prepare.equilibration_integrator, r.scene.prepare.equilibration_collisions)
           for r in sw.runs()}
    assert got == {f"p=30.0/seed={s}": (1e-4, "events", None) for s in (1, 2)} | \
        {f"p=1000.0/seed={s}": (1e-5, "steps", 500) for s in (1, 2)}
    again = asm_rs.Sweep.from_dict(tomllib.loads(sw.to_toml()))
    assert again == sw and [r.scene for r in again.runs()] == [r.scene for r in sw.runs()]
    for bad, match in [({"n": {"accuracy.step": [1e-4]}}, r"along.n: 'n' is not varied; allowed are p, seed"),
                       ({"p": {"accuracy.step": [1e-4]}}, r"along.p.accuracy.step = \[0.0001\]: allowed is a list of 2 values"),
                       ({"p": {"step": [1e-4, 1e-5]}}, r"along.p.step"),
                       ({"p": {"accuracy.step": [1e-4, -1.0]}}, r"accuracy.step = -1.0")]:
        with pytest.raises(asm_rs.InputError, match=match):
            asm_rs.Sweep.build(TEMPLATE, {"p": [30.0, 1000.0], "seed": [1, 2]}, along=bad)
    # the p = 30 runs started (a status.json), the p = 1000 ones not
    plain = asm_rs.Sweep.build(TEMPLATE, {"p": [30.0, 1000.0], "seed": [1, 2]}, ladder="p")
    for s in (1, 2):
        (tmp_path / "runs" / f"p=30.0/seed={s}").mkdir(parents=True)
        (tmp_path / "runs" / f"p=30.0/seed={s}" / "status.json").write_text("{}")
    assert _grows(plain, sw, tmp_path) == ""
    changed = asm_rs.Sweep.build(TEMPLATE, {"p": [30.0, 1000.0], "seed": [1, 2]}, ladder="p", along={"p": {"accuracy.step": [3e-5, 1e-5]}})
    assert _grows(plain, changed, tmp_path) == "its run p=30.0/seed=1 has another scene"


def test_at_sets_fields_of_one_run(tmp_path):
    """[at."RUN"] sets fields of that run only (on top of [along]), reads back from the
    sweep's TOML and names what is wrong with a bad one; a run not started may take it."""
    from asm_rs.sweeps import _grows

    vary = {"seed": [1, 2], "p": [30.0, 1000.0]}
    along = {"p": {"prepare.equilibration_integrator": ["events", "steps"]}}
    at = {"seed=2/p=30.0": {"prepare.equilibration_integrator": "steps", "accuracy.step": 1e-3, "prepare.equilibration_collisions": 500}}
    sw = asm_rs.Sweep.build(TEMPLATE, vary, ladder="p", along=along, at=at)
    got = {r.path: (r.scene.prepare.equilibration_integrator, r.scene.accuracy.step, r.scene.prepare.equilibration_collisions, r.after)
           for r in sw.runs()}
    step = TEMPLATE.accuracy.step
    assert got == {"seed=1/p=30.0": ("events", step, None, None), "seed=1/p=1000.0": ("steps", step, None, "seed=1/p=30.0"),
                   "seed=2/p=30.0": ("steps", 1e-3, 500, None), "seed=2/p=1000.0": ("steps", step, None, "seed=2/p=30.0")}
    again = asm_rs.Sweep.from_dict(tomllib.loads(sw.to_toml()))
    assert again == sw and [r.scene for r in again.runs()] == [r.scene for r in sw.runs()]
    for bad, match in [({"seed=3/p=30.0": {"accuracy.step": 1e-3}}, r'at."seed=3/p=30.0": no such run; allowed are the sweep\'s runs \(seed=1/p=30.0'),
                       ({"seed=1/p=30.0": {}}, r'at."seed=1/p=30.0" = \{\}: allowed is a table of field = value'),
                       ({"seed=1/p=30.0": {"step": 1e-3}}, r'at."seed=1/p=30.0".step'),
                       ({"seed=1/p=30.0": {"accuracy.step": -1.0}}, r"accuracy.step = -1.0")]:
        with pytest.raises(asm_rs.InputError, match=match):
            asm_rs.Sweep.build(TEMPLATE, vary, ladder="p", along=along, at=bad)
    plain = asm_rs.Sweep.build(TEMPLATE, vary, ladder="p", along=along)
    assert _grows(plain, sw, tmp_path) == ""
    (tmp_path / "runs" / "seed=2/p=30.0").mkdir(parents=True)
    (tmp_path / "runs" / "seed=2/p=30.0" / "status.json").write_text("{}")
    assert _grows(plain, sw, tmp_path) == "its run seed=2/p=30.0 has another scene"


def test_progress_counts_equilibration_and_run_collisions(tmp_path, capsys):
    from asm_rs.sweeps import _Progress

    template = TEMPLATE.with_changes(prepare={"equilibration_strain": 0.0, "equilibration_collisions": 100}, run={"collisions": 300})
    runs = asm_rs.Sweep.build(template, {"p": [10.0, 30.0, 100.0, 300.0]}).runs()
    states = [{"state": "done"}, {"state": "equilibrating", "collisions": 50}, {"state": "running", "collisions": 200}, {}]
    for r, st in zip(runs, states):
        (tmp_path / "runs" / r.path).mkdir(parents=True)
        (tmp_path / "runs" / r.path / "status.json").write_text(json.dumps(st))
    _Progress(tmp_path, runs, True).update({}, final=True)
    # (1 + 50/400 + 300/400 + 0) / 4 runs
    assert "runs 0/4 done, 0 failed | 47 % |" in capsys.readouterr().err
    # a stationary equilibration shows its strain so far (its end is not known in advance)
    st = {"state": "equilibrating", "stage": "stationary", "strain": 0.0, "equilibration_strain": 0.274, "tests": 3}
    (tmp_path / "runs" / runs[3].path / "status.json").write_text(json.dumps(st))
    _Progress(tmp_path, runs, True).update({}, final=True)
    assert "| 1 equilibrating to stationarity, at 0.274 strain" in capsys.readouterr().err


def test_a_parameter_named_as_a_column_is_partitioned_by_its_path(tmp_path):
    """Varying run.strain: a partition "strain" would replace every table's strain column in a
    hive-partitioned scan (polars puts the path's value there); it is "run_strain" instead,
    and no table has a column the partitions do not know of."""
    scene = TEMPLATE.with_changes(observables={
        "openings": S.Openings(), "snapshots": S.Snapshots(interval=0.02),
        "response_fields": S.ResponseFields(every=5),
        "velocity_correlation": S.VelocityCorrelation(origin_every=0.02, window=0.02, interval=0.005)})
    out = tmp_path / "s"
    asm_rs.sweep(scene, {"run.strain": [0.03, 0.06], "seed": [1]}, out, processes=1)
    status = json.loads((out / "status.json").read_text())
    assert [s["partition"] for s in status] == ["run_strain=0.03/seed=1", "run_strain=0.06/seed=1"]
    ts = asm_rs.scan(out, "timeseries", finished=True).collect()
    for length, part in ts.group_by("run_strain"):
        # the data's own strain column: samples every 0.01 up to the run's length
        assert part["strain"].n_unique() == len(part) > 1
        assert part["strain"].max() == pytest.approx(length[0], abs=1e-9)
    for table in asm_rs.runner.TABLES:
        columns = set(pl.scan_parquet(out / table, hive_partitioning=False).collect_schema().names())
        assert columns <= asm_rs.sweeps.TABLE_COLUMNS, (table, columns - asm_rs.sweeps.TABLE_COLUMNS)
    assert asm_rs.sweeps.partition_name("accuracy.max_step") == "max_step"
    assert asm_rs.sweeps.partition_name("phi") == "phi"
