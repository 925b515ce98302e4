"""How the seed's observables move with N: one system reproduced at several N.

    asm-rs reproduce examples/sweeps/finite_size_3d.toml --out runs/finite_size_3d   # N = 500
    python examples/finite_size.py runs/finite_size_3d runs/seed_3d [--out docs/seed_3d/finite_size]

Each argument is the folder of a reproduced sweep (``asm-rs reproduce``; its
``analysis/per_pressure.parquet``) of one N, its template's ``system.n``; a recorded
``per_pressure.csv`` is taken as ``N=PATH`` (θ then from nowhere), and a table this script
wrote before (``OUT.csv``, its column ``n``) as its path: its rows of every N with their θ,
so that sweeps whose run folders are gone keep their place (a later source of the same N
replaces them). Per N and pressure:

- the runs (``seeds``) and whether every recorded window passes the stationarity test
  (``stationary``, as ``reproduce`` marks it; both empty for a table without them);
- δz, Ω_c, the typical Ω_c (exp⟨ln Ω_c⟩), Ω_v, f_coll and V_na, each with its standard error
  over strain blocks and seeds, and the Hill index of Ω_c's tail (below 2 its mean rests
  on its largest few values);
- θ of P(f/p) over the last snapshots of each run (its seeds), rattler-free contacts, as
  ``reproduce`` fits it at its top pressure;
- Ω_c/N, the share of collisions whose Ω_c exceeds N (``omega_c_beyond_n``), and for each
  quantity its distance from the largest N's value in combined standard errors. The seed
  predicts Ω_c ~ 1/δz in the bulk; a ``regime`` of ``finite size`` marks a pressure where
  Ω_c at this N is off the largest N's by more than 3 of them and more than 10 %, either
  way (short of it: the response cut off by the box; above it: a tail of large responses
  that the smaller box makes, as in the seed's 3D system), or where more than 1 % of the
  collisions have Ω_c > N (a response larger than the system), ``bulk`` where neither holds
  (the largest N: only the second applies).

Writes ``OUT.csv``, ``OUT.md`` and ``OUT.png`` (each quantity against N, one line per p).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import polars as pl

from asm_rs import analysis as an
from asm_rs.reproduce import analyse, last_snapshots, network
from asm_rs.sweeps import Sweep

QUANTITIES = ("delta_z", "omega_c", "omega_c_typical", "omega_v", "f_coll", "rms_vna")
#: Ω_c off the largest N's by more than this many combined standard errors ...
CUT_OFF = 3.0
#: ... and by more than this fraction of it, either way: finite size
RELATIVE = 0.10
#: or more than this share of the collisions with Ω_c > N
BEYOND_N = 0.01


def theta_per_pressure(out: Path) -> pl.DataFrame:
    """θ with its interval at each pressure, from the rattler-free contacts of the last
    snapshots of each run there (those that keep a network, as ``reproduce`` pools them)."""
    rows = []
    for p, frames in last_snapshots(out).items():
        f = [c["force"].to_numpy()[net[3]] / p for s, c in frames if (net := network(s, c)) is not None]
        forces = np.concatenate(f) if f else np.empty(0)
        if np.count_nonzero(forces > 0) >= 60:
            t = an.small_force_exponent(forces).to_pylist()[0]
            rows.append({"p": p, "theta": t["exponent"], "theta_low": t["exponent_low"], "theta_high": t["exponent_high"]})
    schema = {"p": pl.Float64, "theta": pl.Float64, "theta_low": pl.Float64, "theta_high": pl.Float64}
    return pl.DataFrame(rows, schema=schema)


def earlier_table(path: str) -> pl.DataFrame:
    """The rows of an earlier ``OUT.csv``, each N's as :func:`one_n` gives them."""
    t = pl.read_csv(path)
    return t.select("p", *(c for q in QUANTITIES for c in (q, f"{q}_sem")), "omega_c_tail_index", "omega_c_beyond_n", "seeds",
                    "stationary", "n", "theta", "theta_low", "theta_high").with_columns(pl.col("p").cast(pl.Float64))


def one_n(source: str) -> pl.DataFrame:
    """The rows of one N: a reproduced sweep's folder, or ``N=PATH`` of a per_pressure.csv."""
    if "=" in source and source.endswith(".csv"):
        n, path = source.split("=", 1)
        per_p, theta = pl.read_csv(path), None
        n_particles = int(n)
    else:
        out = Path(source)
        if not (out / "analysis" / "per_pressure.parquet").is_file():
            analyse(out)
        per_p = pl.read_parquet(out / "analysis" / "per_pressure.parquet")
        n_particles = Sweep.load(out / "sweep.toml").template.system.n
        theta = theta_per_pressure(out)
    newer = [("seeds", pl.Int64), ("stationary", pl.Boolean), ("omega_c_tail_index", pl.Float64), ("omega_c_beyond_n", pl.Float64),
             ("omega_c_typical", pl.Float64), ("omega_c_typical_sem", pl.Float64)]
    for col, dtype in newer:
        if col not in per_p.columns:  # a table from before these columns: unknown
            per_p = per_p.with_columns(pl.lit(None, dtype=dtype).alias(col))
    rows = per_p.select("p", *(c for q in QUANTITIES for c in (q, f"{q}_sem")), "omega_c_tail_index", "omega_c_beyond_n", "seeds", "stationary").with_columns(pl.lit(n_particles).alias("n"), pl.col("p").cast(pl.Float64))
    if theta is not None and theta.height:
        rows = rows.join(theta, on="p", how="left")
    else:
        rows = rows.with_columns(*(pl.lit(None, dtype=pl.Float64).alias(c) for c in ("theta", "theta_low", "theta_high")))
    return rows


def finite_size(sources: list[str]) -> pl.DataFrame:
    """Every N's rows, with Ω_c/N, the distance of each quantity from the largest N's at the
    same pressure (in combined standard errors) and the regime."""
    parts: list[pl.DataFrame] = []
    for s in sources:
        part = earlier_table(s) if s.endswith(".csv") and "=" not in s else one_n(s)
        parts = [q.filter(~pl.col("n").is_in(part["n"].unique().to_list())) for q in parts] + [part]
    t = pl.concat(parts, how="diagonal_relaxed").sort("p", "n")
    ref = t.filter(pl.col("n") == pl.col("n").max().over("p")).select(
        "p", *(pl.col(c).alias(f"{c}_ref") for q in QUANTITIES for c in (q, f"{q}_sem")))
    t = t.join(ref, on="p", how="left")
    dist = [((pl.col(q) - pl.col(f"{q}_ref")) / (pl.col(f"{q}_sem") ** 2 + pl.col(f"{q}_sem_ref") ** 2).sqrt()).alias(f"{q}_vs_largest")
            for q in QUANTITIES]
    t = t.with_columns(*dist, omega_c_over_n=pl.col("omega_c") / pl.col("n"))
    largest = pl.col("n") == pl.col("n").max().over("p")
    cut = (pl.col("omega_c_vs_largest").abs() > CUT_OFF) & ((pl.col("omega_c") / pl.col("omega_c_ref") - 1).abs() > RELATIVE) & ~largest
    finite = cut.fill_null(False) | (pl.col("omega_c_beyond_n") > BEYOND_N).fill_null(False)
    t = t.with_columns(regime=pl.when(finite).then(pl.lit("finite size")).otherwise(pl.lit("bulk")), largest=largest)
    first = ["n", "p", "seeds", "stationary", "regime", "largest", "omega_c_over_n", "omega_c_beyond_n", "omega_c_tail_index"]
    rest = [c for q in QUANTITIES for c in (q, f"{q}_sem", f"{q}_vs_largest")] + ["theta", "theta_low", "theta_high"]
    return t.select(first + rest)


def to_markdown(t: pl.DataFrame) -> str:
    def pm(v: float | None, e: float | None) -> str:
        if v is None or not math.isfinite(v):
            return "–"
        return f"{v:.4g} ± {e:.2g}" if e is not None and math.isfinite(e) else f"{v:.4g}"

    head = ["N", "p", "seeds", "stationary", "regime", "Ω_c/N", "Ω_c > N", "δz", "Ω_c", "exp⟨ln Ω_c⟩", "Ω_v", "f_coll", "V_na", "Ω_c tail index",
            "θ [95 %]", "vs largest N [SE]: δz, Ω_c, exp⟨ln Ω_c⟩, Ω_v, f_coll, V_na"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t.iter_rows(named=True):
        st = "–" if r["stationary"] is None else ("yes" if r["stationary"] else "no")
        seeds = "–" if r["seeds"] is None else str(r["seeds"])
        th = "–" if r["theta"] is None else f"{r['theta']:.2f} [{r['theta_low']:.2f}, {r['theta_high']:.2f}]"
        vs = "largest N" if r["largest"] else ", ".join("–" if r[f"{q}_vs_largest"] is None else f"{r[f'{q}_vs_largest']:+.1f}" for q in QUANTITIES)
        lines.append("| " + " | ".join([str(r["n"]), f"{r['p']:g}", seeds, st, r["regime"], f"{r['omega_c_over_n']:.3g}", pm(r["omega_c_beyond_n"], None),
                                          *(pm(r[q], r[f"{q}_sem"]) for q in QUANTITIES), pm(r["omega_c_tail_index"], None),
                                          th, vs]) + " |")
    return "\n".join(lines) + "\n"


def figure(t: pl.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"delta_z": "δz", "omega_c": "Ω_c", "omega_c_typical": "exp⟨ln Ω_c⟩", "omega_v": "Ω_v", "f_coll": "f_coll", "rms_vna": "V_na", "theta": "θ"}
    ns = sorted(t["n"].unique().to_list())
    fig, axes = plt.subplots(1, len(labels), figsize=(3.2 * len(labels), 3.0), constrained_layout=True)
    for ax, (q, name) in zip(axes, labels.items()):
        for (p,), part in t.sort("n").group_by(["p"], maintain_order=True):
            part = part.filter(pl.col(q).is_not_null())
            if part.height == 0:
                continue
            err = part[f"{q}_sem"] if q != "theta" else [part["theta"] - part["theta_low"], part["theta_high"] - part["theta"]]
            ax.errorbar(part["n"], part[q], yerr=err, marker="o", capsize=2, label=f"p = {p:g}")
        ax.set_xscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])  # the sizes run, not the log axis' minor ticks
        ax.minorticks_off()
        if q != "theta":
            ax.set_yscale("log")
        ax.set_xlabel("N")
        ax.set_title(name)
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sources", nargs="+", help="reproduced sweep folders (one N each), N=PATH of a per_pressure.csv, or an earlier OUT.csv")
    ap.add_argument("--out", default="finite_size", help="path of the outputs, without suffix (default: finite_size)")
    a = ap.parse_args()
    t = finite_size(a.sources)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t.write_csv(out.with_suffix(".csv"))
    out.with_suffix(".md").write_text(to_markdown(t), encoding="utf-8")
    figure(t, out.with_suffix(".png"))
    print(to_markdown(t))


if __name__ == "__main__":
    main()
