"""The stationarity test: on series whose answer is known (stationary noise, a drift, a window
too short for its correlations), and in the runner on a scene still compacting (it goes on)
and on a stationary one (it stops), killed and resumed bit for bit."""

import json
import os
import subprocess
import sys

import numpy as np
import polars as pl
import pytest

import asm_rs
from asm_rs import analysis as an
from asm_rs import scene as S
from asm_rs.errors import InputError


def ar1(n: int, tau: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance noise whose autocorrelation decays as exp(-lag / tau) (in samples)."""
    a = np.exp(-1.0 / tau)
    e = rng.normal(size=n) * np.sqrt(1 - a * a)
    x = np.empty(n)
    x[0] = rng.normal()
    for i in range(1, n):
        x[i] = a * x[i - 1] + e[i]
    return x


def series(rng: np.random.Generator, n: int = 500, tau: float = 5.0, drift: float = 0.0) -> pl.DataFrame:
    s = np.arange(n) * 1e-3
    return pl.DataFrame({"strain": s, **{c: ar1(n, tau, rng) + drift * s / s[-1] for c in an.STATIONARY_COLUMNS}})


def test_stationary_noise_passes_a_drift_fails():
    """500 samples of correlated noise (τ = 5 samples): 4 columns, each of its two means and its
    trend within 2.5 SE. Over 100 series most pass (about 70 %: 8 tests at 2.5 SE with 3 to 8
    degrees of freedom); a drift of 2 noise amplitudes over the window (about 3.6 of its SEs)
    always fails, on its difference (the trend over the second half alone, from 5 block means,
    sees it at about 1.5 SE)."""
    rng = np.random.default_rng(1)
    calm = [an.stationarity_test(series(rng)).to_pylist()[0] for _ in range(100)]
    assert 0.55 < np.mean([t["passed"] for t in calm]) < 0.85
    # the decorrelation strain is the integrated autocorrelation: τ = 5 samples of 1e-3
    tau = np.median([t["decorrelation_strain"] for t in calm])
    assert 0.004 < tau < 0.008
    drift = [an.stationarity_test(series(rng, drift=2.0)).to_pylist()[0] for _ in range(50)]
    assert not any(t["passed"] for t in drift)
    assert np.median([t["phi_difference"] for t in drift]) > 3.0
    assert np.median([t["phi_trend"] for t in drift]) > 1.0


def test_a_window_short_for_its_correlations_is_not_decorrelated():
    """τ = 40 samples over 500: the window is 12 τ, under factor = 20 of them."""
    t = an.stationarity_test(series(np.random.default_rng(2), tau=40.0), factor=20.0).to_pylist()[0]
    assert not t["decorrelated"] and not t["passed"] and t["decorrelation_strain"] > 0.02
    # per column: only φ slow (as in the runs, where φ is the slowest), and the window's
    # decorrelation strain is φ's
    rng = np.random.default_rng(2)
    df = series(rng).with_columns(phi=pl.Series(ar1(500, 40.0, rng)))
    t = an.stationarity_test(df, factor=20.0).to_pylist()[0]
    assert t["decorrelation_strain"] == t["phi_decorrelation_strain"] > 0.02 and not t["decorrelated"]
    assert all(0.002 < t[f"{c}_decorrelation_strain"] < 0.01 for c in an.STATIONARY_COLUMNS if c != "phi")


def test_groups_and_constant_columns():
    rng = np.random.default_rng(3)
    df = pl.concat([series(rng).with_columns(p=pl.lit(p)) for p in (10.0, 100.0)])
    df = df.with_columns(phi=pl.lit(0.8))  # constant volume: φ never moves
    t = an.stationarity_test(df, by="p")
    assert t["p"].to_pylist() == [10.0, 100.0]
    assert t["phi_difference"].to_pylist() == [0.0, 0.0] and t["phi_trend"].to_pylist() == [0.0, 0.0]
    assert t["n_samples"].to_pylist() == [500, 500]


@pytest.mark.parametrize(("kw", "field"), [
    (dict(tolerance=0.0), "tolerance"), (dict(factor=float("nan")), "factor"), (dict(blocks=2), "blocks"),
    (dict(columns=["phi", "pressure"]), "timeseries column"), (dict(columns=[]), "columns"),
])
def test_bad_options_are_named(kw, field):
    with pytest.raises(InputError, match=f"invalid {field}"):
        an.stationarity_test(series(np.random.default_rng(4)), **kw)


def test_too_few_samples_is_an_error():
    with pytest.raises(InputError, match="at least 2 \\* blocks = 10 samples"):
        an.stationarity_test(series(np.random.default_rng(5), n=9))


def stationary_scene(**prepare) -> S.Scene:
    return S.Scene.from_dict({
        "system": {"dim": 2, "n": 64, "seed": 1},
        "ensemble": {"kind": "pressure", "pressure": 10.0, "max_compression_rate": 1.0},
        "prepare": {"equilibration_strain": 0.0, "equilibration": "stationary", "stationary_max_strain": 2.0, **prepare},
        "run": {"strain": 0.05},
        "observables": {"timeseries": {"interval": 0.005}, "collisions": {}},
    })


def test_a_stationary_scene_stops_and_records_where(tmp_path):
    """2D N = 64 at p = 10: the test passes (its windows 5/p = 0.5 strain), the strain is in
    status.json with the test's numbers, and the run then starts at strain 0."""
    out = asm_rs.run_scene(stationary_scene(), tmp_path / "s")
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "done"
    r = st["stationarity"]
    assert r["passed"] and r["window"] >= 0.5 and r["strain"] >= 2 * r["window"] * (1 - 1e-9)
    assert r["strain"] < 2.0 and r["tests"] >= 1
    last = r["last_test"]
    assert last["decorrelated"] and all(last[f"{c}_{k}"] <= 2.5 for c in an.STATIONARY_COLUMNS for k in ("difference", "trend"))
    from asm_rs.cli import _summary

    worst = max((last[f"{c}_{k}"], f"{c}_{k}") for c in an.STATIONARY_COLUMNS for k in ("difference", "trend"))
    assert (f"equilibration: stationary after {r['strain']:.4g} strain ({r['tests']} tests; the last's worst: "
            f"{worst[1]} {worst[0]:.2f} SE)") in _summary(asm_rs.runner.info(out))
    ts = pl.read_parquet(out / "timeseries")
    assert ts["strain"].min() >= 0.0 and ts["strain"].max() == pytest.approx(0.05)
    # the samples the test saw are kept: 50 a window, strain from the stage's start, and the
    # last test is the same test applied to the last two windows of them
    eq = pl.read_parquet(out / "stationarity.parquet")
    assert eq.columns == ["strain", *an.STATIONARY_COLUMNS] and eq["strain"].max() == pytest.approx(r["strain"])
    again = an.stationarity_test(eq.filter(pl.col("strain") >= r["strain"] - 2 * r["window"] * (1 + 1e-9))).to_pylist()[0]
    assert again["passed"] and again["mu_difference"] == pytest.approx(last["mu_difference"], rel=1e-12)


def test_a_compacting_scene_goes_on(tmp_path):
    """2D N = 256 at p = 100 right after a fast compression (rate 10): φ climbs by 0.01 over the
    next 0.04 strain. Windows of 0.01 never pass; the test gives up at the cap, says so, and the
    run goes on."""
    scene = stationary_scene(stationary_window=0.01, stationary_max_strain=0.04).with_changes(
        system={"n": 256}, ensemble={"pressure": 100.0, "max_compression_rate": 10.0}, run={"strain": 0.002})
    out = asm_rs.run_scene(scene, tmp_path / "c")
    st = json.loads((out / "status.json").read_text())
    r = st["stationarity"]
    assert st["state"] == "done" and not r["passed"] and r["strain"] >= 0.04 - 1e-12
    assert r["tests"] >= 1 and r["last_test"]["phi_difference"] > 2.5  # φ rose between the windows


def test_bad_stationarity_fields_are_named():
    for field, value in (("stationary_window", 0.0), ("stationary_tolerance", -1.0), ("stationary_factor", float("inf")),
                         ("stationary_max_strain", 0.0)):
        with pytest.raises(InputError, match=f"invalid scene.prepare.{field} = "):
            stationary_scene(**{field: value})
    with pytest.raises(InputError, match='invalid scene.prepare.equilibration = .* allowed is "fixed" or "stationary"'):
        stationary_scene(equilibration="until_done")


def test_killed_in_the_stationarity_test_resumes_bit_for_bit(tmp_path):
    """Killed after a failed test (windows of 0.1 strain are too short for the correlations
    at p = 10): status.json shows that test, and the run resumes bit for bit."""
    scene = stationary_scene(stationary_window=0.1).with_changes(run={"checkpoint_seconds": 1e-9})
    ref = asm_rs.run_scene(scene, tmp_path / "ref")
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(scene.to_toml())
    out = tmp_path / "k"
    env = dict(os.environ, ASM_RS_TEST_SIGNAL_AT="KILL:st150")  # a save per sample, 50 a window
    r = subprocess.run([sys.executable, "-m", "asm_rs", "run", str(scene_file), "--out", str(out)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == -9
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "equilibrating" and st["stage"] == "stationary" and (out / "equilibration.npz").is_file()
    assert st["tests"] >= 1 and st["last_test"]["passed"] is False and st["last_test"]["at"] <= st["equilibration_strain"]
    r = subprocess.run([sys.executable, "-m", "asm_rs", "info", str(out)], capture_output=True, text=True, timeout=60)
    assert f"equilibrating until stationary, at strain {st['equilibration_strain']:.4g} of the stage" in r.stdout, r.stdout
    r = subprocess.run([sys.executable, "-m", "asm_rs", "run", "--resume", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    a, b = (json.loads((d / "status.json").read_text()) for d in (ref, out))
    assert b["equilibration_resumes"] and a["stationarity"] == b["stationarity"]
    for table in ("timeseries", "collisions"):
        assert pl.read_parquet(ref / table).equals(pl.read_parquet(out / table))


def recorded_scene(**run) -> S.Scene:
    return stationary_scene().with_changes(run={"strain": 6.0, "collisions": 50, "stationary": True, **run})


def test_a_recorded_window_goes_on_until_it_passes_the_test(tmp_path):
    """run.stationary: 50 collisions are about 0.05 strain at 2D N = 64, p = 10, too short for
    its correlations; the run goes on, testing each √2 longer window, until the recorded
    timeseries passes the test. The same test on the timeseries as written gives the same."""
    out = asm_rs.run_scene(recorded_scene(), tmp_path / "r")
    st = json.loads((out / "status.json").read_text())
    r = st["recorded_stationarity"]
    assert st["state"] == "done" and r["passed"] and r["tests"] >= 3
    ts = pl.read_parquet(out / "timeseries")
    assert r["window"] == pytest.approx(ts["strain"].max() - ts["strain"].min(), rel=1e-12)
    again = an.stationarity_test(ts).to_pylist()[0]
    assert again["passed"] and again["mu_difference"] == pytest.approx(r["last_test"]["mu_difference"], rel=1e-12)
    from asm_rs.cli import _summary

    assert (f"recorded window: passes the test over {r['window']:.4g} strain ({r['tests']} tests; the last's worst: "
            in _summary(asm_rs.runner.info(out)))
    # where the collisions alone would have stopped, the window fails
    coll = pl.read_parquet(out / "collisions")
    at = float(coll["strain"][49])
    assert at < r["window"] / 4 and not an.stationarity_test(ts.filter(pl.col("strain") <= at + 0.005)).to_pylist()[0]["passed"]
    # without run.stationary: the run stops there (at its first stop with 50 collisions)
    plain = asm_rs.run_scene(recorded_scene(stationary=False), tmp_path / "p")
    assert json.loads((plain / "status.json").read_text())["strain"] < at + 0.01
    assert "recorded_stationarity" not in json.loads((plain / "status.json").read_text())


def test_a_recorded_window_that_does_not_pass_ends_at_the_strain_and_says_so(tmp_path):
    out = asm_rs.run_scene(recorded_scene(strain=0.2), tmp_path / "r")
    st = json.loads((out / "status.json").read_text())
    r = st["recorded_stationarity"]
    assert st["state"] == "done" and st["strain"] == pytest.approx(0.2) and not r["passed"] and r["tests"] >= 1
    # a dilute packing has no pressure (μ is NaN in every sample): the test never has its
    # samples, and the run ends at its strain instead of failing
    dilute = S.Scene.from_dict({"system": {"dim": 2, "n": 32, "seed": 1}, "ensemble": {"kind": "volume", "phi": 0.02},
                                "prepare": {"equilibration_strain": 0.0}, "run": {"strain": 0.05, "stationary": True},
                                "observables": {"timeseries": {"interval": 0.001}}})
    st = json.loads((asm_rs.run_scene(dilute, tmp_path / "dilute") / "status.json").read_text())
    assert st["state"] == "done" and st["recorded_stationarity"] == {"passed": False, "window": None, "tests": 0, "last_test": {}}
    with pytest.raises(InputError, match="invalid scene.run.stationary = true without observables.timeseries"):
        S.Scene.from_dict({**recorded_scene().to_dict(), "observables": {"collisions": {}}})


def test_killed_while_recording_until_stationary_resumes_bit_for_bit(tmp_path):
    """The recorded samples and tests are in the checkpoint: killed at strain 0.3 (after
    failed tests), the resumed run takes the same tests and ends where the unbroken one did."""
    scene = recorded_scene().with_changes(run={"checkpoint_every": 0.05})
    ref = asm_rs.run_scene(scene, tmp_path / "ref")
    scene_file = tmp_path / "scene.toml"
    scene_file.write_text(scene.to_toml())
    out = tmp_path / "k"
    env = dict(os.environ, ASM_RS_TEST_SIGNAL_AT="KILL:0.3")
    r = subprocess.run([sys.executable, "-m", "asm_rs", "run", str(scene_file), "--out", str(out)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == -9
    r = subprocess.run([sys.executable, "-m", "asm_rs", "run", "--resume", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    a, b = (json.loads((d / "status.json").read_text()) for d in (ref, out))
    assert b["resumes"] and a["recorded_stationarity"] == b["recorded_stationarity"] and a["strain"] == b["strain"]
    for table in ("timeseries", "collisions"):
        assert pl.read_parquet(ref / table).equals(pl.read_parquet(out / table))


def test_drift_across_runs_tells_a_shared_drift_from_slow_noise():
    """Six runs of noise slower than their window (τ = 200 samples of 500) fail the
    stationarity test most of the time, yet their halves' differences scatter about 0 and
    the t-test across them holds (p-values about uniform); a drift they share, 3 noise
    amplitudes between the halves (one run's halves differ by about 1 from the noise alone),
    is found."""
    rng = np.random.default_rng(7)

    def runs(drift: float) -> pl.DataFrame:
        return pl.concat([series(rng, tau=200.0, drift=drift).with_columns(seed=pl.lit(k), p=pl.lit(10.0)) for k in range(6)])

    slow = [runs(0.0) for _ in range(40)]
    failed = np.mean([not t["passed"] for df in slow[:5] for t in an.stationarity_test(df, by="seed").to_pylist()])
    assert failed > 0.8
    p = np.array([an.drift_across_runs(df, runs="seed").to_pylist()[0]["phi_drift_p"] for df in slow])
    assert 0.02 <= np.mean(p < 0.05) <= 0.15 and 0.35 < np.median(p) < 0.65
    shared = an.drift_across_runs(runs(6.0), runs="seed").to_pylist()[0]
    assert shared["runs"] == 6 and shared["phi_drift"] > 0 and shared["drift_p"] < 0.01
    one = an.drift_across_runs(slow[0].filter(pl.col("seed") == 0), runs="seed").to_pylist()[0]
    assert one["runs"] == 1 and one["phi_drift_t"] is None and one["drift_p"] is None
    with pytest.raises(InputError, match="invalid runs = None"):
        an.drift_across_runs(slow[0], runs=None)
