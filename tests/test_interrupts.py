"""Ctrl-C wherever the engine works, failures recorded, and the preparation's progress and
checkpoints: Simulation.run and Simulation.prepare stop within a step and raise
KeyboardInterrupt; the CLI stops a preparation or a run between its stops, records where it
is and resumes from there; a SIGKILLed preparation resumes bit for bit."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import asm_rs
from asm_rs import scene as S
from asm_rs.runner import TABLES

# a preparation that takes seconds, so that a signal lands inside it
SLOW = S.Scene(
    system=S.System(dim=2, n=256, seed=1),
    ensemble=S.EnsembleSpec(kind="pressure", pressure=100.0),
    prepare=S.Prepare(equilibration_strain=0.02),
    run=S.RunSpec(strain=0.05, chunk=0.005, checkpoint_every=0.005, checkpoint_seconds=0.5),
    observables=S.Observables(collisions=S.Collisions(every=1, response=True), timeseries=S.TimeSeries(interval=0.005)),
)


def spawn(args, **kw):
    """A child with Ctrl-C's default action, whatever the shell that started the tests did
    with SIGINT."""
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw)


def interrupt_when(proc, ready, timeout=300.0):
    """Sends SIGINT once ``ready()`` holds; returns the seconds the child took to exit, and
    what it printed to stdout and stderr."""
    t0 = time.monotonic()
    while not ready():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)
    t = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return time.monotonic() - t, out, err


def status(out):
    try:
        return json.loads((out / "status.json").read_text())
    except (OSError, ValueError):
        return {}


PY_RUN = """
import sys, asm_rs
sim = asm_rs.Simulation.prepare(dim=2, n=128, pressure=100.0, seed=2, equilibration_strain=0.0)
print("ready", flush=True)
try:
    sim.{call}
except KeyboardInterrupt:
    s = sim.stats()
    print("interrupted", sim.strain, s["collisions"], len(sim.events()), flush=True)
    sim.run(0.001)  # the state it stopped in is a valid one to go on from
    print("went on", sim.strain, flush=True)
"""


@pytest.mark.parametrize("call", ["run(100.0)", "prepare_from(pressure=1e4, max_compression_rate=1e-3)"])
def test_ctrl_c_stops_the_engine_within_a_step(call):
    p = spawn([sys.executable, "-c", PY_RUN.format(call=call)])
    assert p.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    wait, out, err = interrupt_when(p, lambda: True)
    out = out.split()
    assert p.returncode == 0, err
    assert out[0] == "interrupted" and out[-2] == "on"
    # the engine polls Python's handlers every 50 ms, between steps; 100 strain would take
    # hours at this size
    assert wait < 10.0
    if call.startswith("run"):
        strain, events = float(out[1]), int(out[3])
        assert 0 < strain < 100.0 and events > 0  # what it logged before the interrupt is kept


def test_ctrl_c_stops_prepare_in_its_soft_start():
    code = ("import asm_rs\ntry:\n    asm_rs.Simulation.prepare(dim=3, n=2000, pressure=100.0, seed=1, "
            "start='near_jamming')\nexcept KeyboardInterrupt:\n    print('interrupted')\n")
    p = spawn([sys.executable, "-c", code])
    time.sleep(3.0)  # the FIRE compression of the soft packing takes minutes
    wait, out, err = interrupt_when(p, lambda: True)
    assert p.returncode == 0 and out.strip() == "interrupted", err
    assert wait < 10.0


def test_progress_reports_each_stage_and_changes_nothing():
    seen = []
    kw = dict(dim=2, n=64, pressure=10.0, seed=3, equilibration_strain=0.05)
    a = asm_rs.Simulation.prepare(**kw, progress=seen.append)
    b = asm_rs.Simulation.prepare(**kw)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.forces, b.forces)
    stages = [s.stage for s in seen]
    assert stages[0] == "compression" and stages[-1] == "done" and "equilibration" in stages
    assert stages == sorted(stages, key=["compression", "equilibration", "done"].index)
    eq = [s for s in seen if s.stage == "equilibration"]
    assert all(abs(s.pressure - 10.0) < 1e-6 * 10.0 for s in eq)
    assert [s.equilibrated for s in eq] == sorted(s.equilibrated for s in eq) and seen[-1].equilibrated == 1.0
    assert all(s.target == ("pressure", 10.0) and s.elapsed >= 0 for s in seen)
    with pytest.raises(asm_rs.InputError, match="progress"):
        asm_rs.Simulation.prepare(**kw, progress="yes")  # type: ignore[arg-type]


def cli(*args, env=None):
    e = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "asm_rs", *args], capture_output=True, text=True, env=e, timeout=600)


def tables_equal(a, b):
    import pyarrow.parquet as pq

    for name in TABLES:
        if (a / name).is_dir():
            ta, tb = pq.read_table(a / name), pq.read_table(b / name)
            assert ta.num_rows == tb.num_rows and ta.to_pydict() == tb.to_pydict(), name


@pytest.mark.parametrize("at", [1, 4])
def test_preparation_killed_halfway_resumes_bit_for_bit(tmp_path, at):
    """The compression and the equilibration strain save preparation.npz by wall time (every
    chunk here); SIGKILLed there, the run resumes from it and ends as if never interrupted."""
    scene = S.Scene(system=S.System(dim=2, n=64, seed=3), ensemble=S.EnsembleSpec(kind="pressure", pressure=10.0),
                    prepare=S.Prepare(equilibration_strain=0.05),
                    run=S.RunSpec(strain=0.02, chunk=0.01, checkpoint_every=0.01, checkpoint_seconds=1e-9),
                    observables=S.Observables(collisions=S.Collisions(every=1, response=True)))
    ref = asm_rs.run_scene(scene, tmp_path / "ref")
    (tmp_path / "scene.toml").write_text(scene.to_toml())
    out = tmp_path / "b"
    r = cli("run", str(tmp_path / "scene.toml"), "--out", str(out), env={"ASM_RS_TEST_SIGNAL_AT": f"KILL:prep{at}"})
    assert r.returncode == -9
    st = status(out)
    assert st["state"] == "preparing" and st["stage"] in ("compression", "equilibration")
    assert (out / "preparation.npz").is_file() and not (out / "checkpoint.npz").exists()
    r = cli("run", "--resume", str(out))
    assert r.returncode == 0, r.stderr
    assert status(out)["state"] == "done" and not (out / "preparation.npz").exists()
    tables_equal(ref, out)
    with np.load(ref / "checkpoint.npz") as a, np.load(out / "checkpoint.npz") as b:
        for key in ("positions", "forces", "box_length", "strain"):
            assert np.array_equal(a[key].view(np.int64), b[key].view(np.int64)), key


@pytest.mark.parametrize("phase", ["preparing", "running"])
def test_cli_ctrl_c_records_where_it_stopped_and_resumes(tmp_path, phase):
    (tmp_path / "scene.toml").write_text(SLOW.to_toml())
    out = tmp_path / "run"
    p = spawn([sys.executable, "-m", "asm_rs", "run", str(tmp_path / "scene.toml"), "--out", str(out)])
    if phase == "preparing":
        ready = lambda: status(out).get("stage") == "compression"  # noqa: E731
    else:
        ready = lambda: status(out).get("state") == "running"  # noqa: E731
    wait, _, err = interrupt_when(p, ready)
    assert p.returncode == 0, err
    assert wait < 10.0 and "resume" in err and "Traceback" not in err
    st = status(out)
    assert st["state"] == "interrupted"
    if phase == "preparing":
        assert st["phase"] == "preparing" and (out / "preparation.npz").is_file()
    r = cli("info", str(out))
    assert r.returncode == 0 and "interrupted" in r.stdout
    r = cli("run", "--resume", str(out), "-q")
    assert r.returncode == 0, r.stderr
    st = status(out)
    assert st["state"] == "done" and st["strain"] == pytest.approx(SLOW.run.strain)
    r = cli("run", "--resume", str(out))
    assert r.returncode == 0 and "is done" in r.stderr and "[" not in r.stderr  # no empty bar
    r = cli("run", "--resume", str(tmp_path / "nowhere"))
    assert r.returncode == 1 and "does not exist" in r.stderr
    import polars as pl

    c = pl.read_parquet(out / "collisions")
    assert c["id"].is_unique().all() and c["strain"].is_sorted()
    t = pl.read_parquet(out / "timeseries")["strain"].to_numpy()
    assert np.all(np.diff(t) > 0) and np.allclose(t / 0.005, np.round(t / 0.005))  # on its grid, once each


def test_failure_in_preparation_is_recorded(tmp_path):
    """Three particles cannot carry a pressure: the error goes to status.json and `info`."""
    scene = S.Scene(system=S.System(dim=2, n=3, seed=1), ensemble=S.EnsembleSpec(kind="pressure", pressure=10.0))
    (tmp_path / "scene.toml").write_text(scene.to_toml())
    out = tmp_path / "run"
    r = cli("run", str(tmp_path / "scene.toml"), "--out", str(out))
    assert r.returncode == 1 and "UnreachableError" in r.stderr
    st = status(out)
    assert st["state"] == "failed" and st["phase"] == "preparing" and st["error"].startswith("UnreachableError")
    r = cli("info", str(out))
    assert r.returncode == 1 and "failed" in r.stdout and "UnreachableError" in r.stdout
    r = cli("run", str(tmp_path / "scene.toml"), "--out", str(out))
    assert r.returncode == 1 and "--resume" in r.stderr
