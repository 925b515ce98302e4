"""Run folders: Parquet tables that polars and pandas read, with their scene as metadata;
unrequested observables not computed; SIGKILL or Ctrl-C then resume, bit for bit."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import asm_rs
from asm_rs import scene as S
from asm_rs.runner import TABLES

SCENE = S.Scene(
    system=S.System(dim=2, n=64, seed=3),
    ensemble=S.EnsembleSpec(kind="pressure", pressure=10.0),
    prepare=S.Prepare(equilibration_strain=0.1),
    run=S.RunSpec(strain=0.3, chunk=0.01, checkpoint_every=0.05, flush_rows=10),
    observables=S.Observables(
        collisions=S.Collisions(every=1, response=True, pre_state=True),
        openings=S.Openings(),
        timeseries=S.TimeSeries(interval=0.01),
        snapshots=S.Snapshots(interval=0.1),
        response_fields=S.ResponseFields(every=25),
        velocity_correlation=S.VelocityCorrelation(origin_every=0.1, window=0.03, interval=0.005),
    ),
)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "a"
    asm_rs.run_scene(SCENE, out)
    return out


def read_all(out):
    return {name: pq.read_table(out / name) for name in TABLES if (out / name).is_dir()}


def assert_tables_identical(a, b):
    assert a.keys() == b.keys()
    for name in a:
        ta, tb = a[name], b[name]
        assert ta.schema.remove_metadata() == tb.schema.remove_metadata(), name
        assert ta.num_rows == tb.num_rows, name
        for col in ta.column_names:
            x, y = ta[col].combine_chunks(), tb[col].combine_chunks()
            if pa.types.is_floating(x.type):
                assert np.array_equal(x.to_numpy(zero_copy_only=False).view(np.int64),
                                      y.to_numpy(zero_copy_only=False).view(np.int64)), (name, col)
            else:
                assert x.to_pylist() == y.to_pylist(), (name, col)


def test_every_table_reads_with_polars_and_pandas_and_carries_the_scene(full_run):
    status = json.loads((full_run / "status.json").read_text())
    assert status["state"] == "done" and status["strain"] == pytest.approx(0.3)
    for name in TABLES:
        parts = sorted((full_run / name).glob("part-*.parquet"))
        assert parts, f"{name}: no part written"
        df = pl.read_parquet(full_run / name)
        pdf = pd.read_parquet(full_run / name)
        assert len(df) == len(pdf) == sum(pq.ParquetFile(p).metadata.num_rows for p in parts) > 0
        for p in parts:
            md = pq.read_schema(p).metadata
            assert json.loads(md[b"asm_rs.scene"]) == SCENE.to_dict()
            assert md[b"asm_rs.version"].decode() == asm_rs.__version__
            assert md[b"asm_rs.seed"] == b"3"
    assert S.Scene.load(full_run / "scene.toml") == SCENE
    info = asm_rs.info(full_run)
    assert info["rows"]["collisions"] == len(pl.read_parquet(full_run / "collisions"))


def test_table_contents_follow_the_model(full_run):
    c = pl.read_parquet(full_run / "collisions")
    assert c["collision"].to_list() == list(range(len(c)))
    assert (c["v_coll"] < 0).all() and (c["f_coll"] > 0).all()
    np.testing.assert_allclose(c["f_coll"], -c["omega_v"] * c["v_coll"], rtol=1e-12)
    # the state just before a collision is at the target pressure (constant pressure)
    np.testing.assert_allclose(c["pressure"], 10.0, rtol=1e-8)
    # δz = 2D - z over the rattler-free particles; null where all 64 are rattlers
    net = c.filter(pl.col("n_rattlers") < 64)
    np.testing.assert_allclose(net["delta_z"], 4.0 - net["z_rattler_free"], rtol=0, atol=1e-12)
    empty = c.filter(pl.col("n_rattlers") == 64)
    assert empty["delta_z"].is_null().all() and (empty["z_rattler_free"] == 0).all() and c["delta_z"].null_count() == len(empty)
    assert (c["n_opened"] == c["f_open"].list.len()).all()
    assert (c["z"] == 2 * c["n_contacts"] / 64).all()
    ts = pl.read_parquet(full_run / "timeseries")
    np.testing.assert_allclose(ts["strain"], np.arange(31) * 0.01, atol=1e-12)
    np.testing.assert_allclose(ts["pressure"], 10.0, rtol=1e-8)
    np.testing.assert_allclose(ts["mu"], ts["shear_stress"] / ts["pressure"], rtol=1e-12)
    # openings and collisions together are the whole event log, ids without gaps
    o = pl.read_parquet(full_run / "openings")
    ids = np.sort(np.concatenate([c["id"].to_numpy(), o["id"].to_numpy()]))
    assert np.array_equal(ids, np.arange(len(ids)))
    # response fields: one set per 25th collision, ΔV = S_aᵀ Δf is what the table says
    rf = pl.read_parquet(full_run / "response_forces")
    rv = pl.read_parquet(full_run / "response_velocities")
    ids = rf["id"].unique().sort().to_list()
    assert ids == c.filter(pl.col("collision") % 25 == 0)["id"].to_list()
    for ev in ids[:2]:
        f = rf.filter(pl.col("id") == ev)
        v = rv.filter(pl.col("id") == ev).sort("particle")
        pos = v.select("x", "y").to_numpy()
        L, off = v["box_length"][0], v["lees_edwards_offset"][0]
        dv = np.zeros((64, 2))
        for i, k, df in zip(f["i"], f["k"], f["delta_f"]):
            d = pos[k] - pos[i]
            ny = np.round(d[1] / L)
            d[0] -= ny * off
            d[1] -= ny * L
            d[0] -= np.round(d[0] / L) * L
            n = d / np.linalg.norm(d)
            dv[k] += df * n
            dv[i] -= df * n
        np.testing.assert_allclose(v.select("dv_x", "dv_y").to_numpy(), dv, atol=1e-10 * np.abs(dv).max())
    snaps = pl.read_parquet(full_run / "snapshots")
    assert sorted(snaps["strain"].unique().round(9).to_list()) == [0.0, 0.1, 0.2, 0.3]
    vc = pl.read_parquet(full_run / "velocity_correlation")
    assert np.allclose(vc.filter(pl.col("lag") == 0)["c"].to_numpy(), 1.0, rtol=0, atol=1e-15)
    # the norms are those of the timeseries at the same strains; |c| <= 1 (Cauchy-Schwarz)
    ts = pl.read_parquet(full_run / "timeseries").with_columns(pl.col("strain").round(9))
    both = vc.with_columns(pl.col("strain").round(9)).join(ts.select("strain", pl.col("vna2").alias("ts_vna2")), on="strain")
    assert len(both) > 10 and np.allclose(both["vna2"], both["ts_vna2"], rtol=1e-12)
    assert (vc["c"].abs() <= 1.0 + 1e-12).all()
    assert vc["lag"].max() <= 0.03 + 1e-12


def test_unrequested_observables_are_not_computed(tmp_path):
    lean = SCENE.with_changes(observables=S.Observables(openings=S.Openings()), run={"strain": 0.05})
    asm_rs.run_scene(lean, tmp_path / "lean")
    st = json.loads((tmp_path / "lean" / "status.json").read_text())["stats"]
    assert st["collisions"] > 0
    assert (st["responses"], st["pre_states"], st["fields"]) == (0, 0, 0)
    assert sorted(p.name for p in (tmp_path / "lean").iterdir() if p.is_dir()) == ["openings"]
    bare = lean.with_changes(observables=S.Observables(collisions=S.Collisions(response=False)))
    asm_rs.run_scene(bare, tmp_path / "bare")
    st = json.loads((tmp_path / "bare" / "status.json").read_text())["stats"]
    assert (st["responses"], st["pre_states"]) == (0, 0)
    cols = pl.read_parquet(tmp_path / "bare" / "collisions").columns
    assert "v_coll" in cols and "f_coll" not in cols and "pressure" not in cols
    rich = lean.with_changes(observables=S.Observables(collisions=S.Collisions(every=2, pre_state=True)))
    asm_rs.run_scene(rich, tmp_path / "rich")
    st = json.loads((tmp_path / "rich" / "status.json").read_text())["stats"]
    rows = len(pl.read_parquet(tmp_path / "rich" / "collisions"))
    # every 2nd collision (a grazing pair may be measured once more without being logged)
    assert rows <= st["responses"] <= rows + 2 and rows <= st["pre_states"] <= rows + 2
    assert st["responses"] < st["collisions"]


def cli(*args, env=None):
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "asm_rs", *args], capture_output=True, text=True, env=e, timeout=600)


@pytest.mark.parametrize("sig", ["KILL", "INT"])
def test_interrupted_run_resumes_bit_for_bit(full_run, tmp_path, sig):
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(SCENE.to_toml())
    out = tmp_path / "b"
    r = cli("run", str(scene_file), "--out", str(out), env={"ASM_RS_TEST_SIGNAL_AT": f"{sig}:0.19"})
    status = json.loads((out / "status.json").read_text())
    if sig == "KILL":
        assert r.returncode == -9
        assert status["state"] == "running" and status["strain"] == pytest.approx(0.15)
        # parts flushed after the last checkpoint are on disk (resume must drop them)
        with np.load(out / "checkpoint.npz") as z:
            parts = json.loads(str(z["meta"]))["parts"]["collisions"]
        assert len(list((out / "collisions").glob("part-*.parquet"))) > parts
    else:
        assert r.returncode == 0, r.stderr
        assert status["state"] == "interrupted" and status["strain"] == pytest.approx(0.19)
        assert "resume" in r.stderr
    for name in TABLES:
        pl.read_parquet(out / name)  # what was written stays readable
    r = cli("run", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "status.json").read_text())["state"] == "done"
    assert_tables_identical(read_all(full_run), read_all(out))
    with np.load(full_run / "checkpoint.npz") as a, np.load(out / "checkpoint.npz") as b:
        for key in ("positions", "forces", "box_length", "offset", "strain"):
            assert np.array_equal(a[key].view(np.int64), b[key].view(np.int64)), key


def test_info_of_a_run_that_ends_at_a_number_of_collisions():
    from asm_rs.cli import _summary

    scene = SCENE.with_changes(run={"strain": 1.0, "collisions": 20000})
    text = _summary({"scene": scene, "status": {"state": "done", "strain": 0.2116, "collisions": 20004}, "rows": {}})
    assert "state: done at strain 0.2116 of 1, 20004 of 20000 collisions" in text
    assert "collisions" not in _summary({"scene": SCENE, "status": {"state": "done", "strain": 0.1, "collisions": 5}, "rows": {}})
    text = _summary({"scene": SCENE, "status": {"state": "preparing", "stage": "compress", "strain": 0.5}, "rows": {}})
    assert "state: preparing (compress, at strain 0.5 of the preparation)" in text
    text = _summary({"scene": SCENE, "status": {"state": "interrupted", "phase": "preparing", "strain": 0.5}, "rows": {}})
    assert "state: interrupted while preparing (start, at strain 0.5" in text


def test_cli_info_and_refusals(full_run, tmp_path):
    r = cli("info", str(full_run))
    assert r.returncode == 0
    assert "state: done" in r.stdout and "collisions" in r.stdout and "p* = 10" in r.stdout
    # `asm-rs info DIR | head -0`: a reader that closes the pipe first gets no traceback
    p = subprocess.Popen([sys.executable, "-m", "asm_rs", "info", str(full_run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    with p.stderr:
        assert p.wait(timeout=60) == 0 and p.stderr.read() == b""
    r = cli("run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and "InputError" in r.stderr and "scene path" in r.stderr
    r = cli("run", "--resume", str(full_run), "-q")
    assert r.returncode == 0  # a finished run is left as it is
    (tmp_path / "s.toml").write_text(SCENE.to_toml())
    r = cli("run", str(tmp_path / "s.toml"), "--out", str(full_run))
    assert r.returncode == 1 and "not empty" in r.stderr


def test_engine_error_mid_run_keeps_what_was_written(tmp_path, monkeypatch):
    """An engine error at strain 0.12 (injected: the real ones are rare and state-specific)
    flushes every table, records the error in status.json and is raised; every table up to
    the failure reads with polars and pandas."""
    from asm_rs import _simulation

    real = _simulation.Simulation.run_to

    def failing(self, strain):
        if strain > 0.12:
            raise asm_rs.NumericalError("numerical failure at strain 0.12: injected")
        return real(self, strain)

    monkeypatch.setattr(_simulation.Simulation, "run_to", failing)
    out = tmp_path / "failed"
    with pytest.raises(asm_rs.NumericalError, match="injected"):
        asm_rs.run_scene(SCENE, out)
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "failed" and "injected" in status["error"]
    assert status["strain"] == pytest.approx(0.12)
    for name in TABLES:
        if (out / name).is_dir():
            df = pl.read_parquet(out / name)
            pd.read_parquet(out / name)
            if "strain" in df.columns and df.height:
                assert df["strain"].max() <= 0.12 + 1e-12, name
    assert pl.read_parquet(out / "collisions").height > 0
    assert "singular" in pl.read_parquet(out / "collisions").columns


def test_ladder_of_pressures_starts_from_the_previous_run(full_run, tmp_path, capsys):
    """prepare.start_from: a run at p = 100 from the end of the p = 10 run (same system)."""
    scene = SCENE.with_changes(ensemble={"pressure": 100.0}, run={"strain": 0.05},
                               prepare={"start_from": str(full_run.resolve()), "equilibration_strain": 0.05})
    out = asm_rs.run_scene(scene, tmp_path / "p100", progress=True)
    assert f"preparing 2D N = {SCENE.system.n}: from {full_run.resolve()} ..." in capsys.readouterr().err
    ts = pl.read_parquet(out / "timeseries")
    assert ts["strain"][0] == 0.0 and np.allclose(ts["pressure"], 100.0, rtol=1e-8)
    # the start: the p = 10 run's final state, compressed (its φ is below the new one's)
    assert ts["phi"][0] > pl.read_parquet(full_run / "timeseries")["phi"][-1]
    assert S.Scene.load(out / "scene.toml").prepare.start_from == str(full_run.resolve())
    bad = [
        (scene.with_changes(system={"n": 65}), "same system"),
        (scene.with_changes(prepare={"start_from": str(tmp_path / "nope")}), "no finished run"),
    ]
    for k, (sc, match) in enumerate(bad):
        with pytest.raises(asm_rs.InputError, match=match):
            asm_rs.run_scene(sc, tmp_path / f"bad{k}")
    sim = asm_rs.Simulation.prepare(dim=2, n=16, phi=0.5, seed=1, equilibration_strain=0.0)
    with pytest.raises(asm_rs.InputError, match="constant-pressure"):
        sim.prepare_from(pressure=10.0)


def test_ladder_rung_equilibrates_by_steps_when_asked(full_run, tmp_path):
    """prepare.start_from with equilibration_integrator = "steps": the rung is compressed and
    equilibrated by fixed steps (not exact events), then handed over to exact events."""
    from asm_rs.runner import _start_from

    scene = SCENE.with_changes(ensemble={"pressure": 100.0}, run={"strain": 0.02},
                               prepare={"start_from": str(full_run.resolve()), "equilibration_strain": 0.02,
                                        "equilibration_integrator": "steps"})
    sim, _ = _start_from(scene, full_run.resolve())
    assert not sim.exact_events
    out = asm_rs.run_scene(scene, tmp_path / "p100")
    coll, ts = pl.read_parquet(out / "collisions"), pl.read_parquet(out / "timeseries")
    assert len(coll) > 0 and coll["omega_c"].is_finite().all()
    assert (ts["max_overlap"] < 1e-12).all() and np.allclose(ts["pressure"], 100.0, rtol=1e-8)


def test_run_ends_at_a_number_of_collisions(tmp_path):
    scene = SCENE.with_changes(run={"strain": 1.0, "collisions": 50, "checkpoint_every": 0.02})
    out = asm_rs.run_scene(scene, tmp_path / "c")
    st = json.loads((out / "status.json").read_text())
    n = len(pl.read_parquet(out / "collisions"))
    assert st["state"] == "done" and st["collisions"] == n and 50 <= n < 80
    assert st["strain"] < 0.2  # long before the strain bound
    # resuming a finished run leaves it as it is
    asm_rs.run_scene(None, out, resume=True)
    assert len(pl.read_parquet(out / "collisions")) == n


def test_wall_clock_checkpoints_change_nothing_in_the_trajectory(full_run, tmp_path):
    out = asm_rs.run_scene(SCENE.with_changes(run={"checkpoint_seconds": 1e-9}), tmp_path / "w")
    assert_tables_identical(read_all(full_run), read_all(out))
    # a checkpoint (and a flush) at every stop instead of every 0.05 strain
    assert len(list((out / "collisions").glob("*.parquet"))) > 2 * len(list((full_run / "collisions").glob("*.parquet")))


def test_equilibration_by_collisions(tmp_path):
    scene = SCENE.with_changes(prepare={"equilibration_strain": 0.0, "equilibration_collisions": 40},
                               run={"strain": 0.02})
    out = asm_rs.run_scene(scene, tmp_path / "e")
    st = json.loads((out / "status.json").read_text())["stats"]
    c = pl.read_parquet(out / "collisions")
    assert c["strain"].min() >= 0.0 and c["id"].min() == 0  # the log restarted after it
    assert st["collisions"] >= len(c) + 40


def test_equilibration_killed_halfway_resumes_bit_for_bit(tmp_path):
    """An equilibration by collisions checkpoints by wall time; SIGKILLed in it, the run resumes
    from there and ends as if never interrupted."""
    scene = SCENE.with_changes(prepare={"equilibration_strain": 0.0, "equilibration_collisions": 150},
                               run={"strain": 0.03, "checkpoint_seconds": 1e-9})
    ref = asm_rs.run_scene(scene, tmp_path / "ref")
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(scene.to_toml())
    out = tmp_path / "b"
    r = cli("run", str(scene_file), "--out", str(out), env={"ASM_RS_TEST_SIGNAL_AT": "KILL:eq60"})
    assert r.returncode == -9
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "equilibrating" and 60 <= st["collisions"] < 150
    assert (out / "equilibration.npz").is_file() and not (out / "checkpoint.npz").exists()
    r = cli("run", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "done" and st["equilibration_resumes"] and not (out / "equilibration.npz").exists()
    assert_tables_identical(read_all(ref), read_all(out))


def test_one_event_schema_in_events_and_the_collisions_table(full_run):
    """Simulation.events() and the run folder's collisions table share one schema: the table
    is the collision rows without `kind`; the pre-collision state asked for with
    set_observe(pre_state_every=1) is in events() under the same names."""
    from asm_rs._events import EVENT_SCHEMA

    table = pq.read_table(full_run / "collisions").schema.remove_metadata()
    assert table == pa.schema([f for f in EVENT_SCHEMA if f.name != "kind"])
    sim = asm_rs.Simulation.prepare(dim=2, n=64, pressure=10.0, seed=3, equilibration_strain=0.01)
    sim.set_observe(response_every=1, pre_state_every=1)
    sim.run(0.02)
    ev = sim.events()
    assert ev.schema == EVENT_SCHEMA
    coll = pl.from_arrow(ev).filter(pl.col("kind") == "collision")
    assert coll.height > 0 and coll["pressure"].null_count() == 0 and coll["f_coll"].null_count() == 0
    assert coll["collision"].to_list() == list(range(coll.height))
    taken = sim.take_events()
    assert taken.schema == EVENT_SCHEMA and taken.num_rows == ev.num_rows and sim.events().num_rows == 0
    sim.run(0.005)
    later = pl.from_arrow(sim.events()).filter(pl.col("kind") == "collision")
    assert later["collision"].min() == coll.height  # numbers go on counting after a take


def test_a_finished_run_whose_scene_asks_for_more_resumes_from_its_end(tmp_path):
    """run.strain raised in a finished run's scene.toml: resume goes on from its end, and
    the CPU time of a status written before it was recorded starts from the wall time."""
    short = SCENE.with_changes(run={"strain": 0.1})
    out = asm_rs.run_scene(short, tmp_path / "r")
    st = json.loads((out / "status.json").read_text())
    st.pop("cpu_seconds")
    st["wall_seconds"] = 1000.0
    (out / "status.json").write_text(json.dumps(st))
    assert asm_rs.run_scene(None, out, resume=True) == out  # finished: nothing to do
    assert json.loads((out / "status.json").read_text()) == st
    (out / "scene.toml").write_text(SCENE.with_changes(run={"strain": 0.2}).to_toml())
    asm_rs.run_scene(None, out, resume=True)
    again = json.loads((out / "status.json").read_text())
    assert again["state"] == "done" and again["strain"] == pytest.approx(0.2) and again["resumes"] == [pytest.approx(0.1)]
    assert again["cpu_seconds"] >= 1000.0 and again["wall_seconds"] >= 1000.0
    whole = asm_rs.run_scene(SCENE.with_changes(run={"strain": 0.2}), tmp_path / "whole")
    for table in ("collisions", "timeseries"):
        assert pl.read_parquet(out / table).equals(pl.read_parquet(whole / table))
