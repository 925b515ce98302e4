"""The default scene: 2D, N = 256, 50:50 bidisperse (ratio 1.4), constant pressure p = 100.

Prepares a steady state, shears it, prints a summary and writes the event log as Parquet
(with its scene, asm_rs version and seed in the file metadata) that polars and pandas read.

    python examples/shear_default.py [--strain 0.5] [--out runs/default]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

import asm_rs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=2, choices=(2, 3))
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--pressure", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--strain", type=float, default=0.5)
    ap.add_argument("--out", type=Path, default=Path("runs/default"))
    a = ap.parse_args()
    scene = {"dim": a.dim, "n": a.n, "pressure": a.pressure, "sizes": "bidisperse", "size_ratio": 1.4,
             "seed": a.seed, "strain": a.strain}

    t0 = time.perf_counter()
    sim = asm_rs.Simulation.prepare(dim=a.dim, n=a.n, pressure=a.pressure, seed=a.seed)
    print(f"prepared in {time.perf_counter() - t0:.1f} s: {sim}")

    chunks = 50
    n0 = sim.stats()["collisions"]
    t1 = time.perf_counter()
    for c in range(chunks):
        sim.run(a.strain / chunks)
        done = (c + 1) / chunks
        rate = (sim.stats()["collisions"] - n0) / max(time.perf_counter() - t1, 1e-9)
        bar = "#" * int(30 * done)
        sys.stderr.write(f"\r[{bar:<30}] strain {sim.strain:.3f}/{a.strain}  {rate:7.0f} coll/s  "
                         f"p={sim.pressure:.2f}  z={2 * len(sim.forces) / sim.n:.3f}")
        sys.stderr.flush()
    sys.stderr.write("\n")
    wall = time.perf_counter() - t1

    ev = sim.events()
    coll = ev.filter(pc.equal(ev["kind"], "collision"))
    f_coll = np.asarray(coll["f_coll"])
    print(f"{coll.num_rows} collisions, {ev.num_rows - coll.num_rows} openings between collisions "
          f"in {wall:.1f} s; phi={sim.packing_fraction:.4f}, mu={sim.shear_stress / sim.pressure:.4f}")
    if coll.num_rows:
        print(f"mean f_coll/p = {f_coll.mean() / sim.pressure:.4g}, "
              f"mean Omega_c = {np.mean(coll['omega_c']):.4g}, "
              f"contacts opened per collision = {np.mean(coll['n_opened']):.3f}")

    a.out.mkdir(parents=True, exist_ok=True)
    meta = {b"asm_rs.scene": json.dumps(scene).encode(), b"asm_rs.version": asm_rs.__version__.encode(),
            b"asm_rs.seed": str(a.seed).encode()}
    table = ev.replace_schema_metadata(meta)
    pq.write_table(table, a.out / "events.parquet")
    print(f"wrote {a.out / 'events.parquet'}")


if __name__ == "__main__":
    main()
