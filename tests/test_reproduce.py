"""The reproduction command in its quick mode (2D, N = 128, the seed's pressures): the sweep,
the per-pressure table, the exponent table beside the seed's predictions, the figures."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
from polars.testing import assert_frame_equal
import pytest

import asm_rs
from asm_rs import analysis as an
from asm_rs.reproduce import N_SNAPSHOTS, QUICK, reproduce


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "q"
    r = subprocess.run([sys.executable, "-m", "asm_rs", "reproduce", "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    return out, r


def test_quick_reproduction_writes_tables_and_figures(quick):
    out, r = quick
    ex = pl.read_csv(out / "analysis" / "exponents.csv")
    assert ex["quantity"].to_list() == list(an.SEED_PREDICTIONS)
    assert np.allclose(ex["predicted"].to_numpy(), [p.exponent for p in an.SEED_PREDICTIONS.values()])
    assert ex["measured"].is_finite().all()
    assert ((ex["low"] <= ex["measured"]) & (ex["measured"] <= ex["high"])).all()
    assert "| delta_z ~ p |" in (out / "analysis" / "exponents.md").read_text() and "| delta_z ~ p |" in r.stdout
    per_p = pl.read_parquet(out / "analysis" / "per_pressure.parquet")
    assert per_p["p"].to_list() == [10.0, 30.0, 100.0, 300.0, 1000.0]
    assert (per_p["collisions"] >= 2000).all()
    # the collision observables come from the logged collisions of each run
    c = asm_rs.scan(out, "collisions").filter(pl.col("p") == 100.0).collect()
    row = per_p.filter(pl.col("p") == 100.0)
    assert row["f_coll"][0] == pytest.approx(c["f_coll"].drop_nulls().mean(), rel=1e-12)
    assert row["omega_c"][0] == pytest.approx(c["omega_c"].drop_nulls().mean(), rel=1e-12)
    # the typical volumes exp<ln Ω> (over the collisions with a network, as the fits on δz)
    # and the Hill index of Ω_c's largest 1 %
    net = c.filter((pl.col("z_rattler_free") > 0) & pl.col("delta_z").is_finite())
    for name in ("omega_c", "omega_v"):
        assert row[f"{name}_typical"][0] == pytest.approx(math.exp(np.log(net[name].drop_nulls().to_numpy()).mean()), rel=1e-12)
    top = np.sort(c["omega_c"].drop_nulls().to_numpy())[::-1]
    k = math.ceil(0.01 * top.size)
    assert row["omega_c_tail_index"][0] == pytest.approx(k / np.log(top[:k] / top[k]).sum(), rel=1e-12)
    # the collisions whose Ω_c exceeds N = 128, and their share of Σ Ω_c
    oc = c["omega_c"].drop_nulls().to_numpy()
    assert row["omega_c_beyond_n"][0] == pytest.approx(np.mean(oc > 128), abs=1e-15)
    assert row["omega_c_beyond_n_weight"][0] == pytest.approx(oc[oc > 128].sum() / oc.sum(), abs=1e-15)
    # physics that holds at this size: |v_coll| ∝ V_na (Fig. 2b), φ rises toward jamming over
    # the ladder (between neighbouring pressures N = 128 can dilate: its φ_J fluctuates by
    # more than that), μ is near its frictionless value (≈ 0.1 at jamming, larger below), and
    # about one contact opens per collision in the steady state
    slope = ex.filter(pl.col("quantity") == "v_coll ~ rms_vna")["measured"][0]
    assert 0.8 < slope < 1.25
    assert per_p["phi"][-1] > per_p["phi"][0] + 0.01 and per_p["phi"].max() < 0.86
    assert ((per_p["mu"] > 0.05) & (per_p["mu"] < 0.35)).all()
    # (at collisions and between them: 1 − ΔN_c / collisions, ΔN_c ~ 10 here)
    assert ((per_p["opened_per_collision"] > 0.97) & (per_p["opened_per_collision"] < 1.03)).all()
    assert (per_p["n_response_fields"] >= 3).all() and (per_p["f_min_inside"] > 0).all()
    # δz is a mean over the samples that have a rattler-free network (null elsewhere), and
    # network_fraction is their share (0.58 at p = 10 here, 1 at p = 1000)
    ts = asm_rs.scan(out, "timeseries").collect()
    for row in per_p.iter_rows(named=True):
        t = ts.filter(pl.col("p") == row["p"])
        assert row["network_fraction"] == pytest.approx(t["delta_z"].is_not_null().mean(), rel=1e-12)
        assert (t.filter(pl.col("delta_z").is_null())["n_rattlers"] == 128).all()
    assert per_p["network_fraction"][0] < 0.9 and per_p["network_fraction"][-1] == 1.0
    # each pressure's row says how many runs it pools and whether their recorded windows pass
    # the stationarity test, the same test applied to the run's timeseries here
    assert per_p["seeds"].to_list() == [1] * 5 and per_p["drift_p"].to_list() == [None] * 5  # one seed: no drift test
    for row in per_p.iter_rows(named=True):
        t = an.stationarity_test(ts.filter(pl.col("p") == row["p"]))["passed"][0].as_py()
        assert row["stationary"] is t and row["stationary_runs"] == int(t)
    # and what its runs cost: their wall time from each run's status.json (summed, and the
    # longest); the quick runs equilibrate by strain, so no stationarity strain
    for row in per_p.iter_rows(named=True):
        st = json.loads((out / "runs" / f"seed=1/p={row['p']!r}" / "status.json").read_text())
        assert row["core_hours"] == pytest.approx(st["cpu_seconds"] / 3600, rel=1e-12)
        assert row["wall_hours_max"] == pytest.approx(st["wall_seconds"] / 3600, rel=1e-12)
        assert 0 < st["cpu_seconds"] < 1.5 * st["wall_seconds"]  # one thread, mostly
        assert row["stationary_strain"] is None and row["stationary_strain_max"] is None
    # the gap exponent is of the pairs of network particles (rattlers' gaps left out) in the
    # last snapshots at the top pressure
    s = asm_rs.scan(out, "snapshots").filter(pl.col("p") == 1000.0).collect()
    c = asm_rs.scan(out, "snapshot_contacts").filter(pl.col("p") == 1000.0).collect()
    gaps, n_rattler_gaps = [], 0
    for t in sorted(set(s["strain"].to_list()), reverse=True)[:N_SNAPSHOTS]:
        st = s.filter(pl.col("strain") == t).sort("particle")
        pairs = c.filter(pl.col("strain") == t).select("i", "k").to_numpy()
        rat = an.rattlers(128, pairs, 2)
        g = an.pair_gaps(st.select("x", "y").to_numpy(), st["radius"].to_numpy(), st["box_length"][0],
                         st["lees_edwards_offset"][0], 0.05).to_pydict()
        h, out_net = np.asarray(g["gap"]), rat[g["i"]] | rat[g["k"]]
        gaps.append(h[~out_net])
        n_rattler_gaps += int((out_net & (h > 1e-9) & (h <= 0.01)).sum())
    assert n_rattler_gaps > 0  # in the fit window: the check below tells the two sets apart
    gamma = an.small_gap_exponent(np.concatenate(gaps), h_max=0.01)["exponent"][0].as_py()
    assert ex.filter(pl.col("quantity") == "gap")["measured"][0] == pytest.approx(gamma, rel=1e-12)
    for name in ("fig1", "fig2", "fig3", "vs_pressure", "force_distribution", "density_of_states", "omega_c_distribution"):
        png = (out / "figures" / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000, name


def test_reproduce_again_resumes_and_reanalyses(quick):
    out, _ = quick
    before = json.loads((out / "status.json").read_text())
    res = reproduce(None, out, quick=True)
    assert json.loads((out / "status.json").read_text())[0]["state"] == before[0]["state"] == "done"
    assert res["exponents"].num_rows == len(an.SEED_PREDICTIONS)
    with pytest.raises(asm_rs.InputError, match="exactly one"):
        reproduce(None, out)


def test_seed_checks_agree_with_the_reproduction(quick, tmp_path):
    # examples/seed_checks.py: its whole-run fits are reproduce's, its local slopes come from
    # the per-pressure means
    out, _ = quick
    spec = importlib.util.spec_from_file_location("seed_checks", Path(__file__).parents[1] / "examples" / "seed_checks.py")
    checks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(checks)
    ex = pl.read_csv(out / "analysis" / "exponents.csv")
    _, fits = checks.drift(out, 2)
    for row in fits.to_pylist():
        whole = float(row["whole run"].split(" ")[0])
        assert whole == pytest.approx(ex.filter(pl.col("quantity") == row["quantity"])["measured"][0], abs=6e-4), row
    per_p = pl.read_parquet(out / "analysis" / "per_pressure.parquet")
    # the fit window in p: the same fit over the per-pressure means of all but the lowest pressure
    row = fits.to_pylist()[0]
    assert row["quantity"] == "delta_z ~ p" and sorted(per_p["p"])[1] == 30
    upper = per_p.filter(pl.col("p") > per_p["p"].min())
    slope = np.polyfit(np.log(upper["p"].to_numpy()), np.log(upper["delta_z"].to_numpy()), 1)[0]
    assert float(row["p ≥ 30"].split(" ")[0]) == pytest.approx(slope, abs=6e-4)
    local = checks.local_exponents(per_p).to_pylist()[0]
    assert local["quantity"] == "delta_z ~ p"
    slope = np.log(per_p["delta_z"][1] / per_p["delta_z"][0]) / np.log(3.0)
    assert float(local["10-30"].split(" ")[0]) == pytest.approx(slope, abs=6e-4)
    r = subprocess.run([sys.executable, str(Path(__file__).parents[1] / "examples" / "seed_checks.py"), str(out),
                        "--out", str(tmp_path / "checks.md")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "| delta_z ~ p |" in (tmp_path / "checks.md").read_text()
    assert "Integrated autocorrelation strains over the recorded windows" in (tmp_path / "checks.md").read_text()
    # the correlation strains: the stationarity test's, per run, averaged over a pressure's runs
    ts = asm_rs.scan(out, "timeseries").collect()
    keys = ["p", *[k for k in ("seed", "n", "dim") if k in ts.columns]]
    direct = pl.from_arrow(an.stationarity_test(ts, by=keys)).group_by("p").agg(pl.col("phi_decorrelation_strain").mean(), pl.len()).sort("p")
    cs = pl.from_arrow(checks.correlation_strains(out))
    assert cs["p"].to_list() == direct["p"].to_list() and cs["runs"].to_list() == direct["len"].to_list()
    np.testing.assert_allclose(cs["phi"].to_numpy(), direct["phi_decorrelation_strain"].to_numpy(), rtol=1e-12)
    np.testing.assert_allclose(cs["phi_in_5/p"].to_numpy(), cs["phi"].to_numpy() * cs["p"].to_numpy() / 5, rtol=1e-12)


def test_reproduce_no_run_analyses_the_sweep_as_it_is(quick, tmp_path):
    out, _ = quick
    before = (out / "analysis" / "exponents.csv").read_text()
    (out / "analysis" / "exponents.csv").unlink()
    r = subprocess.run([sys.executable, "-m", "asm_rs", "reproduce", "--no-run", "--quick", "--out", str(out), "-q"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "analysis" / "exponents.csv").read_text() == before
    r = subprocess.run([sys.executable, "-m", "asm_rs", "reproduce", "--no-run", "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no sweep.toml there; allowed with --no-run is a sweep folder" in r.stderr


def test_figure_captions_count_the_finished_runs(quick, tmp_path):
    # a run in progress is left out of the analysis, and so of the captions' count
    from asm_rs.reproduce import caption

    out, _ = quick
    (tmp_path / "sweep.toml").write_bytes((out / "sweep.toml").read_bytes())
    for name, state in (("seed=1/p=10.0", "done"), ("seed=1/p=30.0", "running")):
        run = tmp_path / "runs" / name
        run.mkdir(parents=True)
        st = json.loads((out / "runs" / name / "status.json").read_text())
        (run / "status.json").write_text(json.dumps({**st, "state": state}))
    assert caption(tmp_path, False) == "2D, N = 128, seeds 1, 1 runs"


def _example(name):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_finite_size_table_of_a_reproduction(quick, tmp_path):
    # examples/finite_size.py: a reproduced sweep's rows are its per-pressure means, θ at its
    # top pressure is reproduce's; against itself recorded as a larger N it is "bulk" at 0 SE
    out, _ = quick
    fs = _example("finite_size")
    per_p = pl.read_parquet(out / "analysis" / "per_pressure.parquet")
    per_p.write_csv(tmp_path / "per_pressure.csv")
    t = fs.finite_size([str(out), f"256={tmp_path / 'per_pressure.csv'}"])
    small = t.filter(pl.col("n") == 128).sort("p")
    assert small.height == per_p.height and t.filter(pl.col("n") == 256).height == per_p.height
    for q in fs.QUANTITIES:
        assert small[q].to_list() == per_p.sort("p")[q].to_list()
        assert small[f"{q}_vs_largest"].to_list() == [0.0] * small.height
    # at 0 SE from the "larger N" the regime is the share of collisions with Ω_c > N = 128 alone:
    # in the quick 2D sweep 0 at p = 10, most of them at p = 1000
    beyond = per_p.sort("p")["omega_c_beyond_n"]
    assert small["omega_c_beyond_n"].to_list() == beyond.to_list() and beyond[0] < 0.01 < beyond[-1]
    assert small["regime"].to_list() == ["finite size" if b > 0.01 else "bulk" for b in beyond]
    assert not small["largest"].any() and t.filter(pl.col("n") == 256)["largest"].all()
    # against a larger N whose Ω_c is a third (this N's 3x as large, as a tail of large
    # responses makes it), Ω_c off by more than 3 SE is finite size; against 1.05x, never
    # (5 % off): the share beyond N decides alone
    for factor in (1 / 3, 1.05):
        per_p.with_columns(pl.col("omega_c") * factor).write_csv(tmp_path / "scaled.csv")
        s = fs.finite_size([str(out), f"256={tmp_path / 'scaled.csv'}"]).filter(pl.col("n") == 128).sort("p")
        off = s["omega_c_vs_largest"].abs() > 3
        if factor < 1:
            assert (off & (s["omega_c_beyond_n"] <= 0.01)).any()
        want = [(o and factor < 1) or b > 0.01 for o, b in zip(off, s["omega_c_beyond_n"])]
        assert s["regime"].to_list() == ["finite size" if w else "bulk" for w in want], factor
    ex = pl.read_csv(out / "analysis" / "exponents.csv").filter(pl.col("quantity") == "theta")
    assert small["theta"][-1] == pytest.approx(ex["measured"][0], rel=1e-12)
    assert small["seeds"].to_list() == per_p.sort("p")["seeds"].to_list()
    assert small["omega_c_tail_index"].to_list() == per_p.sort("p")["omega_c_tail_index"].to_list()
    r = subprocess.run([sys.executable, str(Path(__file__).parents[1] / "examples" / "finite_size.py"), str(out),
                        f"256={tmp_path / 'per_pressure.csv'}", "--out", str(tmp_path / "fs")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "fs.png").stat().st_size > 0 and "| 128 | 10 |" in (tmp_path / "fs.md").read_text()
    # the table written is a source again (sweeps whose folders are gone): the same rows, θ
    # kept; a later source of the same N replaces its rows, the other N's stay
    again = fs.finite_size([str(tmp_path / "fs.csv")])
    written = pl.read_csv(tmp_path / "fs.csv")
    cols = [*fs.QUANTITIES, "theta", "theta_low", "seeds", "stationary", "regime", "omega_c_vs_largest"]
    assert_frame_equal(again.select(cols), written.select(cols), check_dtypes=False)
    replaced = fs.finite_size([str(tmp_path / "fs.csv"), str(out)])
    assert replaced.shape == written.shape and replaced.filter(pl.col("n") == 128)["theta"].to_list() == small["theta"].to_list()


def test_finite_size_marks_a_response_cut_off_by_the_box(tmp_path):
    # two recorded tables: at p = 1000 the small N's Ω_c lies 5 combined SE below the large
    # N's (finite size), at p = 100 1 SE (bulk); δz's distance is its own
    fs = _example("finite_size")
    cols = {"delta_z": [0.5, 0.2], "omega_v": [3.0, 9.0], "f_coll": [10.0, 60.0], "rms_vna": [4.0, 12.0]}
    base = {"p": [100.0, 1000.0], **cols, **{f"{q}_sem": [0.01, 0.01] for q in cols}}
    se = 2.0 / math.sqrt(2.0)  # combined: 2
    pl.DataFrame({**base, "omega_c": [20.0, 40.0], "omega_c_sem": [se, se]}).write_csv(tmp_path / "small.csv")
    pl.DataFrame({**base, "omega_c": [22.0, 50.0], "omega_c_sem": [se, se], "delta_z": [0.52, 0.2]}).write_csv(tmp_path / "large.csv")
    t = fs.finite_size([f"500={tmp_path / 'small.csv'}", f"8000={tmp_path / 'large.csv'}"]).filter(pl.col("n") == 500).sort("p")
    assert t["omega_c_vs_largest"].to_list() == [pytest.approx(-1.0), pytest.approx(-5.0)]
    assert t["regime"].to_list() == ["bulk", "finite size"]
    # the largest N alone: finite size where more than 1 % of its collisions have Ω_c > N
    pl.DataFrame({**base, "omega_c": [22.0, 50.0], "omega_c_sem": [se, se], "omega_c_beyond_n": [0.002, 0.04]}).write_csv(tmp_path / "beyond.csv")
    alone = fs.finite_size([f"8000={tmp_path / 'beyond.csv'}"]).sort("p")
    assert alone["regime"].to_list() == ["bulk", "finite size"] and alone["largest"].all()
    assert t["delta_z_vs_largest"][0] == pytest.approx(-0.02 / math.sqrt(2e-4))
    assert t["omega_c_over_n"].to_list() == [pytest.approx(0.04), pytest.approx(0.08)]
    assert t["stationary"].to_list() == t["seeds"].to_list() == t["theta"].to_list() == [None, None]
    assert t["omega_c_typical"].to_list() == t["omega_c_tail_index"].to_list() == [None, None]  # tables from before them
    assert "| 500 | 1000 | – | – | finite size |" in fs.to_markdown(t)


def test_run_costs_per_pressure(tmp_path):
    """Per pressure: the runs' wall time summed (core-hours) and the longest, and the mean and
    largest strain at which their stationarity test passed, over the runs that passed."""
    from asm_rs.reproduce import _run_costs

    (tmp_path / "t.toml").write_text(asm_rs.Scene.from_dict(QUICK["template"]).to_toml())
    (tmp_path / "sweep.toml").write_text('scene = "t.toml"\n[vary]\nseed = [1, 2]\np = [10.0, 100.0]\n')
    status = {(1, 10.0): (3600.0, {"passed": True, "strain": 0.5}), (2, 10.0): (7200.0, {"passed": True, "strain": 0.7}),
              (1, 100.0): (1800.0, {"passed": True, "strain": 0.2}), (2, 100.0): (900.0, {"passed": False, "strain": 1.0})}
    for (seed, p), (wall, t) in status.items():
        d = tmp_path / "runs" / f"seed={seed}" / f"p={p!r}"
        d.mkdir(parents=True)
        # the CPU time where recorded (a run that shared its core), else the wall time
        cpu = {"cpu_seconds": wall / 2} if p == 10.0 else {}
        (d / "status.json").write_text(json.dumps({"state": "done", "wall_seconds": wall, **cpu, "stationarity": t}))
    c = _run_costs(tmp_path).sort("p").to_dicts()
    assert c[0] == {"p": 10.0, "core_hours": 1.5, "wall_hours_max": 2.0, "stationary_strain": pytest.approx(0.6), "stationary_strain_max": 0.7}
    assert c[1] == {"p": 100.0, "core_hours": 0.75, "wall_hours_max": 0.5, "stationary_strain": 0.2, "stationary_strain_max": 0.2}


def test_recorded_stationarity_says_whether_the_seeds_share_a_drift():
    """drift_p per pressure is analysis.drift_across_runs's over the seeds: at p = 10 every
    seed's φ climbs by the same amount, at p = 100 the seeds scatter."""
    from asm_rs.reproduce import _recorded_stationarity

    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 200)
    parts = []
    for p, climb in ((10.0, 1.0), (100.0, 0.0)):
        for seed in range(1, 5):
            parts.append(pl.DataFrame({"p": p, "seed": seed, "strain": s, "phi": 0.6 + 0.01 * (climb * s + 0.1 * rng.normal(size=s.size)),
                                       **{c: 1.0 + 0.1 * rng.normal(size=s.size) for c in an.STATIONARY_COLUMNS if c != "phi"}}))
    ts = pl.concat(parts)
    t = _recorded_stationarity(ts, ["p", "seed"], asm_rs.Scene.from_dict(QUICK["template"])).sort("p")
    direct = pl.from_arrow(an.drift_across_runs(ts, runs="seed")).sort("p")
    assert t["seeds"].to_list() == [4, 4] and t["drift_p"].to_list() == direct["drift_p"].to_list()
    assert t["drift_p"][0] < 1e-3 < 0.05 < t["drift_p"][1]


def test_last_snapshots_pool_every_seed(tmp_path):
    """θ and the gaps pool the last snapshots of each run at a pressure, every finished
    seed's."""
    from asm_rs.reproduce import analyse, last_snapshots

    d = QUICK["template"]
    template = asm_rs.Scene.from_dict({**d, "system": {**d["system"], "n": 64},
                                       "prepare": {"equilibration_strain": 0.0, "equilibration_collisions": 50},
                                       "run": {**d["run"], "collisions": 300}})
    asm_rs.sweep(template, {"seed": [1, 2], "p": [100.0]}, tmp_path / "s", processes=1)
    frames = last_snapshots(tmp_path / "s", last=3)[100.0]
    # one pressure: nothing to fit across, and the error says so
    with pytest.raises(asm_rs.InputError, match=r"its finished runs are all at p = 100; allowed is a sweep with finished runs at two pressures"):
        analyse(tmp_path / "s")
    assert [s["seed"][0] for s, _ in frames] == [1, 1, 1, 2, 2, 2]
    for run in (frames[:3], frames[3:]):
        strains = [s["strain"][0] for s, _ in run]
        assert strains == sorted(strains, reverse=True) and len(set(strains)) == 3
        assert all(s["particle"].to_list() == list(range(64)) and (c["strain"] == s["strain"][0]).all()
                   and (c["seed"] == s["seed"][0]).all() for s, c in run)
    # a sweep analysed while it runs: the tables hold its finished runs only
    status = tmp_path / "s" / "runs" / "seed=2" / "p=100.0" / "status.json"
    status.write_text(json.dumps({**json.loads(status.read_text()), "state": "running"}))
    assert [s["seed"][0] for s, _ in last_snapshots(tmp_path / "s", last=3)[100.0]] == [1, 1, 1]
    coll = asm_rs.scan(tmp_path / "s", "collisions").collect()
    finished = asm_rs.scan(tmp_path / "s", "collisions", finished=True).collect()
    assert finished.equals(coll.filter(pl.col("seed") == 1)) and coll["seed"].n_unique() == 2
    status1 = tmp_path / "s" / "runs" / "seed=1" / "p=100.0" / "status.json"
    status1.write_text(json.dumps({**json.loads(status1.read_text()), "state": "interrupted"}))
    with pytest.raises(asm_rs.InputError, match="the sweep has no finished run yet"):
        asm_rs.scan(tmp_path / "s", "collisions", finished=True)


def test_equilibration_curves_of_a_stationary_sweep(tmp_path):
    """figures/equilibration.png: each run's stationary equilibration, as its
    stationarity.parquet holds it, and the strain its status.json says the test passed at."""
    from asm_rs import figures
    from asm_rs.reproduce import _equilibrations

    d = QUICK["template"]
    template = asm_rs.Scene.from_dict({**d, "system": {**d["system"], "n": 32},
                                       "prepare": {"equilibration_strain": 0.0, "equilibration": "stationary", "stationary_window": 0.02},
                                       "run": {**d["run"], "collisions": 50}, "observables": {"timeseries": {"interval": 0.001}}})
    asm_rs.sweep(template, {"seed": [1, 2], "p": [100.0]}, tmp_path / "s", processes=1)
    eq = _equilibrations(tmp_path / "s")
    assert list(eq) == [100.0] and list(eq[100.0]) == ["seed 1", "seed 2"]
    for seed in (1, 2):
        run = tmp_path / "s" / "runs" / f"seed={seed}" / "p=100.0"
        samples, passed = eq[100.0][f"seed {seed}"]
        assert samples.equals(pl.read_parquet(run / "stationarity.parquet"))
        assert passed == json.loads((run / "status.json").read_text())["stationarity"]["strain"] == samples["strain"][-1]
    figures.equilibration(eq, tmp_path / "eq.png")
    assert (tmp_path / "eq.png").stat().st_size > 10_000
