"""What the seed sweep's exponents owe to the choices behind them, after
``asm-rs reproduce``:

    python examples/seed_checks.py runs/seed_3d [--out docs/seed_3d/checks.md]

- **Per pressure**: the columns of ``analysis/per_pressure.parquet`` that docs/seed_3d.md
  shows, under its names.
- **Local exponents**: the slope between each pair of neighbouring pressures, from the
  per-pressure means and their standard errors (``analysis/per_pressure.parquet``). A slope
  that drifts with p says the fit across all pressures averages a crossover.
- **θ and the gap exponent at each pressure**, in several fit windows, over the last
  snapshots of each run at each pressure (as ``reproduce`` pools them), with the gaps
  of all pairs and of the rattler-free network only. The intervals are bootstraps over the
  pooled values, which treat the snapshots as independent.
- **The decorrelation strain in collisions**: γ_d over the strain per collision, per particle.
- **Drift over the recorded run**: φ, 2D − z, μ (samples) and V_na (at the collisions) in
  its first and last fifth (averaged over the seeds at each pressure), and the main
  exponents fitted on the whole runs, their last half and their last fifth (10 strain blocks
  of each run's window; the bootstrap resamples seeds and blocks). A stationary run gives
  the same numbers in each. Beside them, the fit window in p: the same fits without the
  lowest pressure and without the highest.
- **Correlation strains over the recorded windows**: each quantity of the stationarity
  test's integrated autocorrelation strain, also in units of 5/p (the test's first window).
- **Bucklers**: θ with the contacts of network particles that have exactly D + 1 contacts
  left out, beside θ of all the network's contacts.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

import asm_rs
from asm_rs import analysis as an
from asm_rs.reproduce import N_SNAPSHOTS, last_snapshots, network

#: (y, x) pairs of per-pressure columns, under the exponent table's keys
LOCAL = {
    "delta_z ~ p": ("delta_z", "p"),
    "delta_z_raw ~ p": ("delta_z_raw", "p"),
    "omega_c ~ delta_z": ("omega_c", "delta_z"),
    "omega_v ~ delta_z": ("omega_v", "delta_z"),
    "omega_c_typical ~ delta_z": ("omega_c_typical", "delta_z"),
    "omega_v_typical ~ delta_z": ("omega_v_typical", "delta_z"),
    "omega_c ~ p": ("omega_c", "p"),
    "omega_v ~ p": ("omega_v", "p"),
    "f_coll ~ p": ("f_coll", "p"),
    "f_coll/p ~ omega_c": ("f_coll_over_p", "omega_c"),
    "v_coll ~ rms_vna": ("v_coll", "rms_vna"),
    "rms_vna ~ p": ("rms_vna", "p"),
    "decorrelation_strain ~ p": ("decorrelation_strain", "p"),
    "collision_strain ~ p": ("collision_strain", "p"),
    "omega_star ~ delta_z": ("omega_star", "delta_z"),
}
#: per-pressure columns and their names in docs/seed_3d.md
SELECTED = {
    "p": "p", "seeds": "seeds", "stationary_runs": "windows passing", "drift_p": "drift_p", "phi": "φ", "mu": "μ",
    "z": "z", "delta_z": "δz", "delta_z_raw": "2D − z", "network_fraction": "network", "omega_c": "Ω_c",
    "omega_c_typical": "exp⟨ln Ω_c⟩", "omega_c_tail_index": "Ω_c tail index", "omega_c_beyond_n": "Ω_c > N",
    "omega_c_beyond_n_weight": "their share of Σ Ω_c", "omega_v": "Ω_v", "f_coll": "f_coll", "rms_vna": "V_na",
    "decorrelation_strain": "γ_d", "stationary_strain": "strain to pass (mean)", "core_hours": "core-hours",
    "wall_hours_max": "longest run, wall [h]",
}
F_FRACTIONS = (0.01, 0.02, 0.05, 0.1)
H_MAX = (1e-3, 3e-3, 1e-2, 3e-2)


def local_exponents(per_p: pl.DataFrame) -> pa.Table:
    """Slopes d ln y / d ln x between neighbouring pressures, ± one standard error."""
    per_p = per_p.sort("p")
    rows: dict[str, list[object]] = {"quantity": [], "predicted": []}
    ps = per_p["p"].to_list()
    pairs = [f"{ps[j]:g}-{ps[j + 1]:g}" for j in range(len(ps) - 1)]
    for name in pairs:
        rows[name] = []
    for key, (y, x) in LOCAL.items():
        rows["quantity"].append(key)
        rows["predicted"].append(round(an.SEED_PREDICTIONS[key].exponent, 3))
        for j, name in enumerate(pairs):
            a, b = per_p.row(j, named=True), per_p.row(j + 1, named=True)
            if not all(isinstance(r[c], float) and r[c] > 0 for r in (a, b) for c in (x, y)):
                rows[name].append("")
                continue
            dx, dy = math.log(b[x] / a[x]), math.log(b[y] / a[y])
            slope = dy / dx
            # relative standard errors (0 where the table has none: p, γ_d, Δγ_c, ω*)
            rel = [(r.get(f"{c}_sem") or 0.0) / r[c] for r in (a, b) for c in (y, x)]
            err = math.sqrt(rel[0] ** 2 + rel[2] ** 2 + slope**2 * (rel[1] ** 2 + rel[3] ** 2)) / abs(dx)
            rows[name].append(f"{slope:.3f} ± {err:.3f}" if err > 0 else f"{slope:.3f}")
    return pa.table(rows)


def decorrelation_in_collisions(per_p: pl.DataFrame, n: int) -> pa.Table:
    """The decorrelation strain γ_d in collisions, γ_d / (strain per collision), with the strain
    per collision recovered from Δγ_c = (strain per collision) N / Ω_c."""
    per = pl.col("collision_strain") * pl.col("omega_c") / n
    return per_p.sort("p").select(
        "p", per.alias("strain_per_collision"), "decorrelation_strain",
        (pl.col("decorrelation_strain") / per / n).alias("decorrelation_collisions_over_n"),
    ).to_arrow()


WINDOW_FITS = {
    "delta_z ~ p": ("timeseries", "pressure", "delta_z"),
    "delta_z_raw ~ p": ("timeseries", "pressure", "delta_z_raw"),
    "omega_c ~ delta_z": ("collisions", "delta_z", "omega_c"),
    "omega_v ~ delta_z": ("collisions", "delta_z", "omega_v"),
    "omega_c ~ p": ("collisions", "pressure", "omega_c"),
    "f_coll ~ p": ("collisions", "pressure", "f_coll"),
    "rms_vna ~ p": ("collisions", "pressure", "rms_vna"),
}
FIFTH = 5


def correlation_strains(out: Path) -> pa.Table:
    """Per pressure, over each run's recorded window: the integrated autocorrelation strain of
    each quantity of the stationarity test (mean over the runs, and in units of 5/p, the
    test's first window), the window, and how many runs' windows pass the test."""
    ts = asm_rs.scan(out, "timeseries", finished=True).collect()
    runs = ["p", *[k for k in ("seed", "n", "dim") if k in ts.columns]]
    t = pl.from_arrow(an.stationarity_test(ts, by=runs))
    assert isinstance(t, pl.DataFrame)
    taus = [f"{c}_decorrelation_strain" for c in an.STATIONARY_COLUMNS]
    return (
        t.group_by("p").agg(runs=pl.len(), passed=pl.col("passed").sum(), window=pl.col("window").mean(), *[pl.col(c).mean() for c in taus])
        .with_columns(*[(pl.col(c) * pl.col("p") / 5.0).alias(c.replace("decorrelation_strain", "in_5/p")) for c in taus])
        .rename({c: c.replace("_decorrelation_strain", "") for c in taus})
        .select("p", "runs", "passed", "window", *an.STATIONARY_COLUMNS, *[f"{c}_in_5/p" for c in an.STATIONARY_COLUMNS])
        .sort("p").to_arrow()
    )


def drift(out: Path, dim: int) -> tuple[pa.Table, pa.Table]:
    """First and last fifth of each run (averaged over the runs at a pressure: its seeds),
    and the main fits over the later parts of the runs."""
    net = pl.when(pl.col("z_rattler_free") > 0).then(pl.col("delta_z"))  # null: no network
    ts = asm_rs.scan(out, "timeseries", finished=True).collect()
    runs = ["p", *[k for k in ("seed", "n", "dim") if k in ts.columns]]
    ts = ts.sort(*runs, "strain").with_columns(delta_z=net, delta_z_raw=2.0 * dim - pl.col("z"))
    coll = asm_rs.scan(out, "collisions", finished=True).collect().sort(*runs, "strain").with_columns(delta_z=net)
    rows: dict[str, list[object]] = {"p": [], "runs": [], "strain": []}
    for (p,), t in ts.group_by(["p"], maintain_order=True):
        c = coll.filter(pl.col("p") == p)
        heads: dict[str, list[float]] = {}
        tails: dict[str, list[float]] = {}
        strains = []
        for key, run in t.group_by(runs, maintain_order=True):
            cr = c.filter(pl.all_horizontal([pl.col(k) == v for k, v in zip(runs, key)]))
            strains.append(float(run["strain"].max() - run["strain"].min()))
            for df, col in ((run, "phi"), (run, "delta_z_raw"), (run, "mu"), (cr, "rms_vna")):
                fifth = max(1, df.height // FIFTH)
                heads.setdefault(col, []).append(float(df[col].head(fifth).mean()))
                tails.setdefault(col, []).append(float(df[col].tail(fifth).mean()))
        rows["p"].append(p)
        rows["runs"].append(len(strains))
        rows["strain"].append(float(np.mean(strains)))
        for col in heads:
            rows.setdefault(col, []).append(f"{np.mean(heads[col]):.4g} → {np.mean(tails[col]):.4g}")
    fits: dict[str, list[object]] = {"quantity": list(WINDOW_FITS)}
    clusters = [k for k in runs if k != "p"]
    units = [*clusters, "block"]
    pressures = sorted(ts["p"].unique())
    windows = [("whole run", 1.0, None), ("last half", 0.5, None), ("last fifth", 1 / FIFTH, None)]
    if len(pressures) >= 4:  # the fit window in p: without the lowest pressure, without the highest
        windows += [(f"p ≥ {pressures[1]:g}", 1.0, pl.col("p") > pressures[0]),
                    (f"p ≤ {pressures[-2]:g}", 1.0, pl.col("p") < pressures[-1])]
    parts = {frac: {"timeseries": _tails(ts, frac, runs), "collisions": _tails(coll, frac, runs)} for _, frac, _ in windows}
    for label, frac, keep in windows:
        data = parts[frac]
        if keep is not None:
            data = {k: v.filter(keep) for k, v in data.items()}
        fits[label] = [
            _interval(an.fit_vs(data[table], x, y, by="p", blocks=units, clusters=clusters or None).fit.to_pylist()[0])
            for table, x, y in WINDOW_FITS.values()
        ]
    return pa.table(rows), pa.table(fits)


def _tails(df: pl.DataFrame, frac: float, runs: list[str]) -> pl.DataFrame:
    """The last ``frac`` of each run's rows, with 10 strain blocks each."""
    parts = []
    for _, part in df.group_by(runs, maintain_order=True):
        part = part.tail(max(1, round(frac * part.height)))
        parts.append(part.with_columns(block=pl.Series(an.strain_blocks(part["strain"].to_numpy(), 10))))
    return pl.concat(parts)


def window_exponents(out: Path) -> tuple[pa.Table, pa.Table]:
    """θ for several f_max fractions, γ for several h_max, at each pressure."""
    theta: dict[str, list[object]] = {"p": [], "n_forces": []}
    gamma: dict[str, list[object]] = {"p": [], "pairs": [], "n_gaps": []}
    for p, frames in sorted(last_snapshots(out).items()):
        forces, unbuckled, gaps_all, gaps_net = [], [], [], []
        for s, c in frames:
            net = network(s, c)
            if net is None:
                continue
            pos, pairs, rat, keep = net
            forces.append(c["force"].to_numpy()[keep])
            # bucklers: network particles with exactly D + 1 contacts
            buckler = np.bincount(pairs[keep].ravel(), minlength=len(pos)) == pos.shape[1] + 1
            unbuckled.append(c["force"].to_numpy()[keep & ~(buckler[pairs[:, 0]] | buckler[pairs[:, 1]])])
            g = an.pair_gaps(pos, s["radius"].to_numpy(), float(s["box_length"][0]), float(s["lees_edwards_offset"][0]), max(H_MAX))
            h, i, k = (g.column(n).to_numpy() for n in ("gap", "i", "k"))
            gaps_all.append(h)
            gaps_net.append(h[~(rat[i] | rat[k])])
        if not forces:
            continue
        f = np.concatenate(forces)
        theta["p"].append(p)
        theta["n_forces"].append(int((f > 0).sum()))
        for frac in F_FRACTIONS:
            r = an.small_force_exponent(f, f_max_fraction=frac).to_pylist()[0]
            theta.setdefault(f"f_max_fraction={frac:g}", []).append(_interval(r))
        r = an.small_force_exponent(np.concatenate(unbuckled), f_max_fraction=0.05).to_pylist()[0]
        theta.setdefault("no bucklers, f_max_fraction=0.05", []).append(_interval(r))
        for label, parts in (("all", gaps_all), ("rattler-free", gaps_net)):
            h = np.concatenate(parts)
            gamma["p"].append(p)
            gamma["pairs"].append(label)
            gamma["n_gaps"].append(int(((h > 1e-9) & (h <= 1e-2)).sum()))
            for h_max in H_MAX:
                r = an.small_gap_exponent(h, h_max=h_max).to_pylist()[0]
                gamma.setdefault(f"h_max={h_max:g}", []).append(_interval(r))
    return pa.table(theta), pa.table(gamma)


def _interval(r: dict[str, float]) -> str:
    return f"{r['exponent']:.3f} [{r['exponent_low']:.3f}, {r['exponent_high']:.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, help="a sweep folder that asm-rs reproduce has analysed")
    ap.add_argument("--out", type=Path, help="also write the tables to this Markdown file")
    args = ap.parse_args()
    per_p = pl.read_parquet(args.dir / "analysis" / "per_pressure.parquet")
    theta, gamma = window_exponents(args.dir)
    snap = asm_rs.scan(args.dir, "snapshots").select(pl.col("particle").max()).collect()
    n = int(snap.item()) + 1
    dim = 3 if "z" in asm_rs.scan(args.dir, "snapshots").collect_schema().names() else 2
    drifts, window_fits = drift(args.dir, dim)
    selected = per_p.select([pl.col(c).alias(name) for c, name in SELECTED.items() if c in per_p.columns])
    text = (
        "Per pressure (the columns docs/seed_3d.md shows):\n\n"
        + an.to_markdown(selected.to_arrow())
        + "\nLocal exponents between neighbouring pressures (± one standard error):\n\n"
        + an.to_markdown(local_exponents(per_p))
        + "\nDrift over the recorded run, first fifth → last fifth:\n\n"
        + an.to_markdown(drifts, digits=4)
        + "\nThe main exponents over the later part of each run, and without the lowest or the highest pressure:\n\n"
        + an.to_markdown(window_fits)
        + "\nIntegrated autocorrelation strains over the recorded windows (mean over the runs;"
        " `_in_5/p`: in units of the stationarity test's first window, 5/p; `passed`: runs whose"
        " window passes the test):\n\n"
        + an.to_markdown(correlation_strains(args.dir))
        + "\nThe decorrelation strain in collisions (per particle):\n\n"
        + an.to_markdown(decorrelation_in_collisions(per_p, n))
        + f"\nθ of P(f/p) ~ (f/p)^θ, rattler-free forces of the last {N_SNAPSHOTS} snapshots, by the"
        " fraction of the smallest forces fitted (seed: 0.44):\n\n"
        + an.to_markdown(theta)
        + "\nγ of P(h) ~ h^−γ, gaps of the same snapshots, by the largest gap fitted, h_max"
        " (seed: 0.38; n_gaps: gaps in (1e-9, 1e-2]):\n\n"
        + an.to_markdown(gamma)
    )
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
