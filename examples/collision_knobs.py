"""Do the accuracy presets move the collision statistics? From one prepared state per seed,
each preset runs the same strain by exact events; per run: the collisions per particle per
unit strain, the mean −v_coll and f_coll with their standard errors, their product with the
rate (the closing velocity a particle's collisions sum to per unit strain), and the share of
quick re-closings (the pair had opened within the last 10 collisions).

    python examples/collision_knobs.py --n 256 --pressure 100 --strain 0.2   # 3D, about 25 min here
    python examples/collision_knobs.py --sweep data/seed_3d_stationary --pressure 100 --strain 0.008 --presets balanced fast

`--sweep DIR`: each seed starts from the last snapshot of its run at `--pressure` in the sweep
folder DIR (its N; no equilibration, the run was stationary) instead of a packing prepared
and equilibrated for `--strain`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import polars as pl

import asm_rs
import asm_rs.analysis as an


def quick_reclosings(co: pl.DataFrame, within: int = 10) -> np.ndarray:
    """Per collision: whether its pair opened within the last ``within`` collisions."""
    last: dict[tuple[int, int], int] = {}
    out = np.zeros(co.height, dtype=bool)
    for c, (i, k, oi, ok) in enumerate(co.select("i", "k", "open_i", "open_k").iter_rows()):
        out[c] = c - last.get((min(i, k), max(i, k)), -within - 1) <= within
        for a, b in zip(oi or [], ok or []):
            last[(min(a, b), max(a, b))] = c
    return out


def last_snapshot(sweep: str, seed: int, p: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Positions, radii, box length and Lees–Edwards offset of the last snapshot of the run
    (seed, p) of a sweep."""
    runs = asm_rs.scan(sweep, "snapshots").filter((pl.col("seed") == seed) & (pl.col("p") == p))
    s = runs.filter(pl.col("strain") == pl.col("strain").max()).collect().sort("particle")
    if s.is_empty():
        raise SystemExit(f"{sweep} has no snapshot of seed = {seed}, p = {p:g}")
    xyz = [c for c in ("x", "y", "z") if c in s.columns]
    return s.select(xyz).to_numpy(), s["radius"].to_numpy(), float(s["box_length"][0]), float(s["lees_edwards_offset"][0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, default=3, choices=(2, 3))
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--pressure", type=float, default=100.0)
    ap.add_argument("--strain", type=float, default=0.2, help="equilibration, then each preset's run")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--presets", nargs="+", default=["exact", "balanced", "fast"], choices=("exact", "balanced", "fast"))
    ap.add_argument("--sweep", help="start each seed from the last snapshot of its run at --pressure in this sweep folder")
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        if args.sweep:
            positions, radii, box, offset = last_snapshot(args.sweep, seed, args.pressure)
        else:
            base = asm_rs.Simulation.prepare(dim=args.dim, n=args.n, pressure=args.pressure, seed=seed, start="near_jamming",
                                             equilibration_strain=args.strain, max_compression_rate=1.0)
            positions, radii, box, offset = base.positions, base.radii, base.box_length, base.lees_edwards_offset
        n, dim = positions.shape
        for preset in args.presets:
            t0 = time.perf_counter()
            sim = asm_rs.Simulation.from_state(positions, radii, box, lees_edwards_offset=offset,
                                               ensemble="pressure", pressure=args.pressure, max_compression_rate=1.0, accuracy=preset)
            sim.run(args.strain)
            co = pl.DataFrame(sim.events()).filter(pl.col("kind") == "collision")
            v, f = -co["v_coll"].to_numpy(), co["f_coll"].to_numpy()
            f = f[np.isfinite(f)]  # NaN where the network is singular
            rate = co.height / args.strain / n
            rows.append({"seed": seed, "preset": preset, "collisions": co.height, "per particle and strain": round(rate, 1),
                         "−v_coll": f"{v.mean():.3f} ± {v.std() / np.sqrt(v.size):.3f}",
                         "f_coll": f"{f.mean():.2f} ± {f.std() / np.sqrt(f.size):.2f}",
                         "rate × (−v_coll)": round(float(rate * v.mean()), 1), "quick re-closings": round(float(quick_reclosings(co).mean()), 3),
                         "seconds": round(time.perf_counter() - t0)})
            print(rows[-1], flush=True)
    t = pl.DataFrame(rows)
    print(f"\n{dim}D, N = {n}, p = {args.pressure:g}, {args.strain:g} strain a run\n")
    print(an.to_markdown(t.to_arrow(), digits=4))


if __name__ == "__main__":
    main()
