"""The seed's figures and exponent table from fresh simulations, in one command.

    asm-rs reproduce examples/sweeps/seed_3d.toml --out runs/seed_3d   # the seed's 3D data
    asm-rs reproduce --quick --out runs/quick                          # 2D, N = 128, a minute

It runs (or resumes) the sweep, then :func:`analyse` writes::

    DIR/analysis/per_pressure.{csv,md,parquet}   means per pressure with standard errors
    DIR/analysis/exponents.{csv,md}              each fitted exponent with its interval,
                                                 beside the seed's prediction
    DIR/figures/*.png                            Figs. 1-3 and the rest (matplotlib)

Fits are of per-pressure means, with 95 % intervals from a two-stage bootstrap within each
pressure: over its runs (seeds), then over the strain blocks of each drawn run (10 per
run), so that a run's fluctuations slower than its blocks count as the seeds' scatter.
Singular collisions (no linear response) drop out of the response observables. A sweep
analysed while it runs (``asm-rs reproduce --no-run --out DIR``) gives its finished runs.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from . import analysis as an
from .errors import InputError
from .scene import Scene
from .sweeps import Sweep, scan, sweep, sweep_info

__all__ = ["QUICK", "analyse", "last_snapshots", "network", "reproduce"]

#: The quick mode: a 2D ladder of the seed's pressures, N = 128 (about a minute here).
QUICK: dict[str, Any] = {
    "ladder": "p",
    "template": {
        "system": {"dim": 2, "n": 128, "sizes": "bidisperse", "size_ratio": 1.4, "seed": 1},
        "ensemble": {"kind": "pressure", "pressure": 10.0, "max_compression_rate": 1.0},
        "prepare": {"equilibration_strain": 0.0, "equilibration_collisions": 1000},
        "run": {"strain": 10.0, "collisions": 2000, "chunk": 0.0005, "checkpoint_every": 0.05},
        "observables": {
            "collisions": {"every": 1, "response": True, "pre_state": True},
            "openings": {},
            "timeseries": {"interval": 0.0005},
            "snapshots": {"interval": 0.002},
            "response_fields": {"every": 500},
            "velocity_correlation": {"origin_every": 0.01, "window": 0.1, "interval": 0.0005},
        },
    },
    "vary": {"seed": [1], "p": [10.0, 30.0, 100.0, 300.0, 1000.0]},
}

N_BLOCKS = 10
#: Snapshots per run pooled for P(f/p) and the gaps (the last ones of each run at a pressure).
N_SNAPSHOTS = 10


def reproduce(
    sweep_spec: Sweep | str | Path | None,
    out: str | Path,
    *,
    quick: bool = False,
    client: Any = None,
    processes: int | None = None,
    progress: bool = False,
) -> dict[str, pa.Table]:
    """Runs (or resumes) ``sweep_spec`` (a :class:`Sweep` or a sweep file; :data:`QUICK`
    with ``quick=True``) into ``out``, then :func:`analyse` it. Returns its tables."""
    if quick == (sweep_spec is not None):
        raise InputError("invalid reproduce: give exactly one of a sweep file and quick=True")
    sw = Sweep.from_dict(QUICK) if quick else sweep_spec if isinstance(sweep_spec, Sweep) else Sweep.load(sweep_spec)  # type: ignore[arg-type]
    if "p" not in dict(sw.vary):
        raise InputError("invalid sweep: allowed is a sweep that varies p (the exponents are fits across pressures)")
    summary = sweep(sw, out=out, client=client, processes=processes, progress=progress)
    failed = [r for r in summary.to_pylist() if r["state"] != "done"]
    if failed:
        raise InputError(f"invalid sweep: {len(failed)} run(s) did not finish ({failed[0]['error']}); run the same command again to resume")
    return analyse(out, quick=quick)


def _blocks(df: pl.DataFrame, keys: list[str]) -> pl.DataFrame:
    """Adds ``block``: N_BLOCKS strain windows of each run (runs are the groups of ``keys``)."""
    parts = []
    for _, part in df.group_by(keys, maintain_order=True):
        parts.append(part.with_columns(block=pl.Series(an.strain_blocks(part["strain"].to_numpy(), N_BLOCKS))))
    return pl.concat(parts)


def analyse(out: str | Path, *, quick: bool = False) -> dict[str, pa.Table]:
    """The per-pressure means, the exponent table and the figures of the sweep in ``out``;
    ``quick`` marks the figures as the quick mode's (short runs, not for publication)."""
    out = Path(out)
    coll = scan(out, "collisions", finished=True).collect()
    if "p" not in coll.columns:
        raise InputError(f"invalid out = {str(out)!r}: allowed is the folder of a sweep that varies p")
    pressures = coll["p"].unique().sort().to_list()
    if len(pressures) < 2:
        raise InputError(f"invalid out = {str(out)!r}: its finished runs are all at p = {pressures[0]:g}; allowed is a sweep "
                         f"with finished runs at two pressures or more (the fits are across pressures; asm-rs info {out} "
                         "shows where its runs stand)")
    run_keys = ["p", *[k for k in coll.columns if k in ("seed", "n", "dim")]]
    runs = [k for k in run_keys if k != "p"]  # a run's blocks share its slow fluctuations
    units = [*runs, "block"]
    # δz is undefined where every particle is a rattler (logs written before this hold 2D there)
    no_network = pl.when(pl.col("z_rattler_free") > 0).then(pl.col("delta_z"))
    coll = _blocks(coll.sort([*run_keys, "strain"]), run_keys).with_columns(
        delta_z=no_network,
        v=-pl.col("v_coll"),
        f_coll_over_p=pl.col("f_coll") / pl.col("pressure"),
        f_open_mean=pl.col("f_open").list.mean(),
    )
    # N of each run: a partition, or the sweep's
    n = pl.col("n") if "n" in coll.columns else pl.lit(Sweep.load(out / "sweep.toml").template.system.n)
    coll = coll.with_columns(n_particles=n)
    # Fig. 3c: <f_coll> against <Ω_v><|v_coll|> (per row Ω_v·<|v|>, so that the mean is the product)
    coll = coll.with_columns(omega_v_times_v=pl.col("omega_v") * pl.col("v").mean().over(run_keys))
    ts = _blocks(scan(out, "timeseries", finished=True).collect().sort([*run_keys, "strain"]), run_keys).with_columns(delta_z=no_network)
    # 2D − z with the rattlers kept (the dimension: a partition column, or the sweep's)
    dim = pl.col("dim") if "dim" in ts.columns else pl.lit(Sweep.load(out / "sweep.toml").template.system.dim)
    ts = ts.with_columns(delta_z_raw=2.0 * dim - pl.col("z"))

    def fit(data: pl.DataFrame, x: str, y: str, average: Literal["arithmetic", "geometric"] = "arithmetic") -> an.FitVs:
        return an.fit_vs(data, x, y, by="p", blocks=units, clusters=runs or None, average=average)

    fits: dict[str, an.FitVs] = {
        "delta_z ~ p": fit(ts, "pressure", "delta_z"),
        "delta_z_raw ~ p": fit(ts, "pressure", "delta_z_raw"),
        "omega_c ~ delta_z": fit(coll, "delta_z", "omega_c"),
        "omega_v ~ delta_z": fit(coll, "delta_z", "omega_v"),
        "omega_c_typical ~ delta_z": fit(coll, "delta_z", "omega_c", "geometric"),
        "omega_v_typical ~ delta_z": fit(coll, "delta_z", "omega_v", "geometric"),
        "omega_c ~ p": fit(coll, "pressure", "omega_c"),
        "omega_v ~ p": fit(coll, "pressure", "omega_v"),
        "f_coll ~ p": fit(coll, "pressure", "f_coll"),
        "f_coll/p ~ omega_c": fit(coll, "omega_c", "f_coll_over_p"),
        "f_coll ~ omega_v*v_coll": fit(coll, "omega_v_times_v", "f_coll"),
        "v_coll ~ rms_vna": fit(coll, "rms_vna", "v"),  # |v_coll|
        "rms_vna ~ p": fit(coll, "pressure", "rms_vna"),
        "f_open ~ f_coll": fit(coll.filter(pl.col("n_opened") > 0), "f_coll", "f_open_mean"),
    }
    other: dict[str, pa.Table] = {}
    extra: list[pl.DataFrame] = []  # more per-pressure columns
    vc_dir = out / "velocity_correlation"
    decor: pl.DataFrame | None = None
    if vc_dir.is_dir():
        d0 = pl.from_arrow(an.decorrelation_strain(scan(out, "velocity_correlation", finished=True).collect(), by=run_keys))
        assert isinstance(d0, pl.DataFrame)
        decor = d0
        d = d0.filter(pl.col("decorrelation_strain").is_finite() & (pl.col("decorrelation_strain") > 0))
        if d.height >= 2:
            other["decorrelation_strain ~ p"] = an.power_law_fit(d["p"].to_numpy(), d["decorrelation_strain"].to_numpy())
    # the strain between collisions inside Ω_c: the system's strain per collision times N/Ω_c
    if (out / "snapshots").is_dir():
        n = scan(out, "snapshots", finished=True).group_by(run_keys).agg(n=pl.col("particle").max() + 1).collect()
        dg = (
            coll.group_by(run_keys)
            .agg(per=(pl.col("strain").max() - pl.col("strain").min()) / (pl.col("collision").max() - pl.col("collision").min()),
                 omega_c=pl.col("omega_c").mean())
            .join(n, on=run_keys)
            .with_columns(collision_strain=pl.col("per") * pl.col("n") / pl.col("omega_c"))
            .group_by("p").agg(pl.col("collision_strain").mean()).sort("p")
        )
        extra.append(dg)
        if dg.height >= 2:
            other["collision_strain ~ p"] = an.power_law_fit(dg["p"].to_numpy(), dg["collision_strain"].to_numpy())
    snaps = last_snapshots(out)
    top = max(snaps) if snaps else None
    spectra: dict[float, np.ndarray] = {}
    forces: dict[float, np.ndarray] = {}
    for p, frames in sorted(snaps.items()):
        # the rattler-free networks of the run's last snapshots that have one (at low p the
        # whole packing can be rattlers); P(f/p) and the gaps pool them, D(ω) is the newest's
        f_parts, h_parts = [], []
        for s, c in frames:
            net = network(s, c)
            if net is None:
                continue
            pos, pairs, rat, keep = net
            L, off = float(s["box_length"][0]), float(s["lees_edwards_offset"][0])
            f_parts.append(c["force"].to_numpy()[keep] / p)
            if p not in spectra:
                # the whole spectrum (dense) up to N_c = 8000 (3D N = 2000 has ≈ 5000): D(ω) needs it
                big = keep.sum() > 8000
                spectra[p] = an.spectrum(pos, L, off, pairs[keep], k=600 if big else None, method="sparse" if big else "dense")
            if p == top:
                # the gaps between network particles: rattlers' gaps are not those of the packing
                g = an.pair_gaps(pos, s["radius"].to_numpy(), L, off, 0.05)
                i, k = g.column("i").to_numpy(), g.column("k").to_numpy()
                h_parts.append(g.column("gap").to_numpy()[~(rat[i] | rat[k])])
        if f_parts:
            forces[p] = np.concatenate(f_parts)
        if h_parts:
            other["theta"] = an.small_force_exponent(forces[p])
            other["gap"] = an.small_gap_exponent(np.concatenate(h_parts), h_max=0.01)
    openings = scan(out, "openings", finished=True).collect() if (out / "openings").is_dir() else None
    st = pl.from_arrow(an.stationarity(coll, openings, by=run_keys))
    assert isinstance(st, pl.DataFrame)
    col = "opened_per_collision" if openings is not None else "opened_at_collision"
    extra.append(st.group_by("p").agg(pl.col(col).mean().alias("opened_per_collision")))
    if (out / "response_forces").is_dir():
        m = pl.from_arrow(an.correlation_volume_minima(scan(out, "response_forces", finished=True), scan(out, "response_velocities", finished=True), coll, by=run_keys))
        assert isinstance(m, pl.DataFrame)
        extra.append(m.group_by("p").agg(pl.col("f_min_inside", "h_min_inside").mean(), pl.len().alias("n_response_fields")))
    extra.append(_recorded_stationarity(ts, run_keys, Sweep.load(out / "sweep.toml").template))
    extra.append(_run_costs(out))
    per_p = _per_pressure(fits, ts, coll, decor, spectra, extra)
    if "omega_star" in per_p.column_names:
        w = pl.from_arrow(per_p.select(["delta_z", "omega_star"])).drop_nulls()
        assert isinstance(w, pl.DataFrame)
        if w.height >= 2:
            other["omega_star ~ delta_z"] = an.power_law_fit(w["delta_z"].to_numpy(), w["omega_star"].to_numpy())
    table = an.exponent_table({**fits, **other})
    adir, fdir = out / "analysis", out / "figures"
    adir.mkdir(exist_ok=True)
    fdir.mkdir(exist_ok=True)
    pq.write_table(per_p, adir / "per_pressure.parquet")
    for name, t in (("per_pressure", per_p), ("exponents", table)):
        _write_csv(t, adir / f"{name}.csv")
        (adir / f"{name}.md").write_text(an.to_markdown(t) + "\n", encoding="utf-8")
    omega_c = {float(p): g["omega_c"].drop_nulls().to_numpy() for (p,), g in coll.group_by("p")}
    _figures(out, fdir, fits, per_p, forces, spectra, omega_c, caption(out, quick))
    return {"per_pressure": per_p, "exponents": table, "fits": pa.concat_tables([f.fit.append_column("quantity", pa.array([k])) for k, f in fits.items()])}


def _recorded_stationarity(ts: pl.DataFrame, run_keys: list[str], scene: Scene) -> pl.DataFrame:
    """Per pressure: ``seeds`` (runs), and whether every run's recorded window passes the
    stationarity test (``analysis.stationarity_test`` at the scene's tolerance and factor;
    null where a run has too few samples for it), with ``stationary_runs`` passing, and
    ``drift_p``: whether the runs share a drift (``analysis.drift_across_runs``; small: they
    do; null for one run)."""
    cols = ["strain", *an.STATIONARY_COLUMNS]
    ts = ts.filter(pl.all_horizontal([pl.col(c).is_finite() for c in cols]))
    runs = ts.select(run_keys).unique()
    passed = runs.with_columns(passed=pl.lit(None, pl.Boolean))
    enough = ts.group_by(run_keys).agg(pl.len() >= 10).filter(pl.col("len")).drop("len")  # 2 x 5 blocks
    if enough.height:
        t = pl.from_arrow(an.stationarity_test(ts.join(enough, on=run_keys), by=run_keys,
                                               tolerance=scene.prepare.stationary_tolerance, factor=scene.prepare.stationary_factor))
        assert isinstance(t, pl.DataFrame)
        passed = runs.join(t.select(*run_keys, "passed"), on=run_keys, how="left")
    per_p = passed.group_by("p").agg(
        seeds=pl.len().cast(pl.Int64),
        stationary=pl.when(pl.col("passed").is_null().any()).then(None).otherwise(pl.col("passed").all()),
        stationary_runs=pl.col("passed").sum().cast(pl.Int64),
    )
    others = [k for k in run_keys if k != "p"]
    if not others:
        return per_p.with_columns(drift_p=pl.lit(None, pl.Float64))
    drift = pl.from_arrow(an.drift_across_runs(ts, runs=others, by="p"))
    assert isinstance(drift, pl.DataFrame)
    return per_p.join(drift.select("p", "drift_p"), on="p", how="left")


def _run_costs(out: Path) -> pl.DataFrame:
    """Per pressure, from :func:`asm_rs.sweeps.sweep_info`: ``core_hours`` (the CPU time of
    its runs, summed), ``wall_hours_max`` (its longest run) and, for stationary
    equilibrations, the strain at which the test passed (``stationary_strain``, the mean over
    the runs that passed, and ``stationary_strain_max``; null where none did)."""
    runs = pl.from_arrow(sweep_info(out))
    assert isinstance(runs, pl.DataFrame)
    passed = pl.when(pl.col("stationary").fill_null(False)).then(pl.col("equilibration_strain").cast(pl.Float64))
    return runs.group_by(pl.col("p").cast(pl.Float64)).agg(
        core_hours=pl.col("cpu_hours").sum(), wall_hours_max=pl.col("wall_hours").max(),
        stationary_strain=passed.mean(), stationary_strain_max=passed.max())


def _equilibrations(out: Path) -> dict[float, dict[str, tuple[pl.DataFrame, float | None]]]:
    """Each run's stationary equilibration (its ``stationarity.parquet``) and the strain at
    which its test passed (:func:`asm_rs.sweeps.sweep_info`), by pressure and seed."""
    res: dict[float, dict[str, tuple[pl.DataFrame, float | None]]] = {}
    for r, row in zip(Sweep.load(out / "sweep.toml").runs(), sweep_info(out).to_pylist()):
        samples = out / "runs" / r.path / "stationarity.parquet"
        if not samples.is_file():
            continue
        label = ", ".join(f"{k} {v}" for k, v in r.partition if k != "p") or r.path
        res.setdefault(float(r.scene.ensemble.pressure or math.nan), {})[label] = (
            pl.read_parquet(samples), float(row["equilibration_strain"]) if row["stationary"] else None)
    return res


def network(s: pl.DataFrame, c: pl.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """A snapshot's rattler-free network: positions, contact pairs, the rattlers (per
    particle) and the contacts between network particles (per contact); ``None`` where fewer
    than 10 such contacts are left (at low p the whole packing can be rattlers)."""
    pos = s.select([a for a in ("x", "y", "z") if a in s.columns]).to_numpy()
    pairs = c.select("i", "k").to_numpy()
    rat = an.rattlers(len(pos), pairs, pos.shape[1])
    keep = ~(rat[pairs[:, 0]] | rat[pairs[:, 1]])
    return None if keep.sum() < 10 else (pos, pairs, rat, keep)


def last_snapshots(out: str | Path, last: int = N_SNAPSHOTS) -> dict[float, list[tuple[pl.DataFrame, pl.DataFrame]]]:
    """The ``last`` snapshots (particles sorted by index, contacts) of each run at each
    pressure of the sweep in ``out`` (its seeds), run after run, each run's newest first."""
    out = Path(out)
    if not (out / "snapshots").is_dir():
        return {}
    s = scan(out, "snapshots", finished=True).collect()
    run_keys = ["p", *[k for k in s.columns if k in ("seed", "n", "dim")]]
    c = scan(out, "snapshot_contacts", finished=True).collect()
    res: dict[float, list[tuple[pl.DataFrame, pl.DataFrame]]] = {}
    for key, sp in s.sort(run_keys).group_by(run_keys, maintain_order=True):
        cp = c.filter(*[pl.col(k) == v for k, v in zip(run_keys, key)])
        strains = sorted(set(sp["strain"].to_list()), reverse=True)[:last]
        res.setdefault(float(key[0]), []).extend(
            (sp.filter(pl.col("strain") == t).sort("particle"), cp.filter(pl.col("strain") == t)) for t in strains)
    return res


def _per_pressure(fits: Mapping[str, an.FitVs], ts: pl.DataFrame, coll: pl.DataFrame, decor: pl.DataFrame | None,
                  spectra: Mapping[float, np.ndarray], extra: list[pl.DataFrame]) -> pa.Table:
    base = pl.from_arrow(fits["delta_z ~ p"].means)
    assert isinstance(base, pl.DataFrame)
    out = base.select("p", pl.col("y_mean").alias("delta_z"), pl.col("y_sem").alias("delta_z_sem"))
    raw = pl.from_arrow(fits["delta_z_raw ~ p"].means)
    assert isinstance(raw, pl.DataFrame)
    out = out.join(raw.select("p", pl.col("y_mean").alias("delta_z_raw"), pl.col("y_sem").alias("delta_z_raw_sem")), on="p")
    for col in ("phi", "mu", "z"):
        out = out.join(ts.group_by("p").agg(pl.col(col).mean(), (pl.col(col).std() / pl.len().sqrt()).alias(f"{col}_sem")), on="p")
    for name, key in (("omega_c", "omega_c ~ p"), ("omega_v", "omega_v ~ p"), ("f_coll", "f_coll ~ p"), ("rms_vna", "rms_vna ~ p")):
        m = pl.from_arrow(fits[key].means)
        assert isinstance(m, pl.DataFrame)
        out = out.join(m.select("p", pl.col("y_mean").alias(name), pl.col("y_sem").alias(f"{name}_sem")), on="p")
    for name, key in (("omega_c_typical", "omega_c_typical ~ delta_z"), ("omega_v_typical", "omega_v_typical ~ delta_z")):
        m = pl.from_arrow(fits[key].means)
        assert isinstance(m, pl.DataFrame)
        out = out.join(m.select("p", pl.col("y_mean").alias(name), pl.col("y_sem").alias(f"{name}_sem")), on="p")
    # how heavy Ω_c's tail is: its mean converges slowly below 2 (tail_index's docstring)
    tails = {p: _tail_index(g["omega_c"].to_numpy()) for (p,), g in coll.group_by("p")}
    out = out.join(pl.DataFrame({"p": list(tails), "omega_c_tail_index": list(tails.values())}, schema_overrides={"omega_c_tail_index": pl.Float64}), on="p", how="left")
    # the collisions whose Ω_c exceeds N (a response larger than the system), and their
    # share of the mean: the finite-size regime of the seed's argument
    big = pl.col("omega_c") > pl.col("n_particles")
    beyond = coll.filter(pl.col("omega_c").is_finite()).group_by("p").agg(
        omega_c_beyond_n=big.mean(), omega_c_beyond_n_weight=pl.col("omega_c").filter(big).sum() / pl.col("omega_c").sum())
    out = out.join(beyond, on="p", how="left")
    for name, key, col in (("v_coll", "v_coll ~ rms_vna", "y"), ("f_open", "f_open ~ f_coll", "y"), ("f_coll_over_p", "f_coll/p ~ omega_c", "y")):
        m = pl.from_arrow(fits[key].means)
        assert isinstance(m, pl.DataFrame)
        out = out.join(m.select("p", pl.col(f"{col}_mean").alias(name), pl.col(f"{col}_sem").alias(f"{name}_sem")), on="p")
    m = pl.from_arrow(fits["f_coll ~ omega_v*v_coll"].means)
    assert isinstance(m, pl.DataFrame)
    out = out.join(m.select("p", pl.col("x_mean").alias("omega_v_times_v")), on="p")
    # Fig. 2a's x: f_coll over the collisions that opened contacts (those with an f_open)
    m = pl.from_arrow(fits["f_open ~ f_coll"].means)
    assert isinstance(m, pl.DataFrame)
    out = out.join(m.select("p", pl.col("x_mean").alias("f_coll_opening"), pl.col("x_sem").alias("f_coll_opening_sem")), on="p")
    counts = coll.group_by("p").agg(collisions=pl.len(), singular_fraction=pl.col("singular").mean())
    # the part of the samples with a rattler-free network (δz defined)
    counts = counts.join(ts.group_by("p").agg(network_fraction=pl.col("delta_z").is_not_null().mean()), on="p")
    out = out.join(counts, on="p")
    for e in extra:
        out = out.join(e, on="p", how="left")
    if decor is not None:
        out = out.join(decor.group_by("p").agg(pl.col("decorrelation_strain").mean()), on="p", how="left")
    if spectra:
        w = pl.DataFrame({"p": list(spectra), "omega_star": [_omega_star(v) for v in spectra.values()]})
        out = out.join(w, on="p", how="left")
    return out.sort("p").to_arrow()


def _tail_index(values: np.ndarray, top_fraction: float = 0.01) -> float | None:
    """The Hill index of the largest 1 % of the finite positive values (None below 200 values)."""
    values = values[np.isfinite(values) & (values > 0)]
    return float(an.tail_index(values, top_fraction=top_fraction, n_boot=2)["exponent"][0].as_py()) if values.size >= 200 else None


def _omega_star(lam: np.ndarray) -> float | None:
    try:
        return an.onset_frequency(lam, plateau=(0.5, 1.5))
    except InputError:
        return None


def _write_csv(t: pa.Table, path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(t.column_names)
        w.writerows(zip(*(t.column(c).to_pylist() for c in t.column_names)))


QUICK_CAVEAT = "quick mode: N = 128 and short runs, far from stationary; a test of the pipeline, not for publication"


def caption(out: Path, quick: bool) -> str:
    """What the figures of the sweep in ``out`` show: dimension, N, seeds, and quick mode."""
    # the runs analysed: those scan(..., finished=True) takes
    runs = zip(Sweep.load(Path(out) / "sweep.toml").runs(), sweep_info(out).to_pylist())
    scenes = [r.scene for r, info in runs if info["state"] == "done"]
    join = lambda v: ", ".join(str(x) for x in sorted(v))  # noqa: E731
    text = (f"{join({s.system.dim for s in scenes})}D, N = {join({s.system.n for s in scenes})}, "
            f"seeds {join({s.system.seed for s in scenes})}, {len(scenes)} runs")
    return f"{text}; {QUICK_CAVEAT}" if quick else text


def _figures(out: Path, fdir: Path, fits: Mapping[str, an.FitVs], per_p: pa.Table, forces: Mapping[float, np.ndarray],
             spectra: Mapping[float, np.ndarray], omega_c: Mapping[float, np.ndarray], caption: str) -> None:
    from . import figures

    # each fit's line, under the names of its key "y ~ x"
    rows = []
    for key, f in fits.items():
        y, x = key.split(" ~ ")
        rows.append({"x": x, "y": y, "exponent": float(f.fit["exponent"][0].as_py()), "prefactor": float(f.fit["prefactor"][0].as_py()),
                     "predicted": an.SEED_PREDICTIONS[key].exponent})
    fit_rows = pl.DataFrame(rows).with_columns(
        x=pl.when(pl.col("y") == "f_open").then(pl.lit("f_coll_opening")).otherwise(pl.col("x")))
    t = pl.from_arrow(per_p)
    assert isinstance(t, pl.DataFrame)
    t = t.with_columns(
        pl.col("f_coll_over_p").alias("f_coll/p"), pl.col("f_coll_over_p_sem").alias("f_coll/p_sem"),
        pl.col("omega_v_times_v").alias("omega_v*v_coll"),
    )
    figures.loglog(t, [("f_coll_opening", "f_open", "Fig. 2a: f_open vs f_coll (collisions that open contacts)"), ("rms_vna", "v_coll", "Fig. 2b: |v_coll| vs V_na")],
                   fdir / "fig2.png", fits=fit_rows, caption=caption)
    figures.loglog(t, [("delta_z", "omega_c", "Fig. 3a: Ω_c vs δz"), ("delta_z", "omega_v", "Fig. 3b: Ω_v vs δz"),
                       ("omega_v*v_coll", "f_coll", "Fig. 3c: f_coll vs Ω_v·|v_coll| (f_coll = Ω_v|v_coll| per collision)"), ("omega_c", "f_coll/p", "Fig. 3d: f_coll/p vs Ω_c")],
                   fdir / "fig3.png", fits=fit_rows, caption=caption)
    figures.loglog(t, [("p", "delta_z", "δz vs p"), ("p", "mu", "μ vs p"), ("p", "phi", "φ vs p", False), ("p", "f_coll", "f_coll vs p")],
                   fdir / "vs_pressure.png", fits=fit_rows, caption=caption)
    if forces:
        curves = {}
        for p, fp in forces.items():
            h = an.force_distribution(fp, 1.0, bins=40)
            curves[f"p = {p:g}"] = (h["center"].to_numpy(), h["density"].to_numpy())
        figures.curves(curves, fdir / "force_distribution.png", xlabel="f / p", ylabel="P(f / p)", title="force distribution (rattler-free networks of the last snapshots)", caption=caption)
    curves = {}
    for p, v in sorted(omega_c.items()):
        v = np.sort(v[np.isfinite(v) & (v > 0)])
        if v.size >= 2:
            # P(Ω_c > x) against x over the typical value, at up to 300 ranks spaced in log
            rank = np.unique(np.geomspace(1, v.size, 300).astype(int))
            curves[f"p = {p:g}"] = (v[v.size - rank] / math.exp(np.log(v).mean()), rank / v.size)
    if curves:
        figures.curves(curves, fdir / "omega_c_distribution.png", xlabel="Ω_c / exp⟨ln Ω_c⟩", ylabel="P(Ω_c > x)",
                       title="the tail of Ω_c (every collision with a response)", caption=caption)
    if spectra:
        curves = {}
        for p, lam in spectra.items():
            d = an.density_of_states(lam, bins=30)
            curves[f"p = {p:g}"] = (d["center"].to_numpy(), d["density"].to_numpy())
        figures.curves(curves, fdir / "density_of_states.png", xlabel="ω", ylabel="D(ω)", title="spectrum of N (rattler-free network, newest snapshot with one)", caption=caption)
    eq = _equilibrations(out)
    if eq:
        figures.equilibration(eq, fdir / "equilibration.png", caption=f"stationary equilibrations, dashed: where the test passed; {caption}")
    if (out / "response_forces").is_dir() and "z" not in scan(out, "response_velocities", finished=True).collect_schema().names():
        rf = scan(out, "response_forces", finished=True).collect()
        rv = scan(out, "response_velocities", finished=True).collect()
        p_mid = sorted(rf["p"].unique().to_list())[len(rf["p"].unique()) // 2]
        figures.collision_snapshot(rf.filter(pl.col("p") == p_mid), rv.filter(pl.col("p") == p_mid), fdir / "fig1.png",
                                   caption=f"p = {p_mid:g}; {caption}")
