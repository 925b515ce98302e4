"""Collisions per second for each solver policy, side by side on the same states, and the cost
per unit strain against N.

    python examples/bench.py [--strain-b1 0.002] [--strain-b2 0.0002]
                             [--scaling 256,512,1024,2048] [--skip-scaling] [--skip-policies]

B1 is 2D, N = 1024, p = 100 and B2 is 3D, N = 2048, p = 1000: preparing N = 2000 in 3D at
p = 1000 from random takes hours on this machine, so B2 is the recorded 3D N = 256 state
tiled 2×2×2 (contacts and forces are those of a valid state; the copies decorrelate as they
shear). States are read from
`rust/asm-core/benches/states/` (recorded by the throughput example; missing ones are
prepared and recorded here, which takes long for B2; 2D states are sheared by 0.05 after
the compression, 3D ones are recorded as compressed). Every policy shears a copy of the same
state by the same strain, one after the other in this one process, one thread. The scaling
part prepares (or reads) 2D states at p = 100 for each N up to --prepare-max and tiles that
one for larger N, shears each by a strain that gives about 600 collisions, and fits cost per
unit strain ∝ N^a.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

import asm_rs

#: strain sheared after the compression before a state is recorded (as the throughput example)
EQUILIBRATION = {2: 0.05, 3: 0.0}
STATES = Path(__file__).resolve().parent.parent / "rust" / "asm-core" / "benches" / "states"


def read_state(path: Path) -> dict:
    """A recorded configuration: header `D N L offset strain`, then `x.. radius` per particle."""
    lines = path.read_text().split("\n")
    d, n, length, offset, _ = lines[0].split()
    rows = np.array([[float(v) for v in line.split()] for line in lines[1 : 1 + int(n)]])
    return dict(positions=rows[:, : int(d)], radii=rows[:, int(d)], box_length=float(length),
                offset=float(offset))


def write_state(path: Path, sim: asm_rs.Simulation) -> None:
    x, a = sim.positions, sim.radii
    head = f"{x.shape[1]} {len(a)} {sim.box_length!r} {sim.lees_edwards_offset!r} {sim.strain!r}"
    body = "\n".join(" ".join(repr(float(v)) for v in [*p, r]) for p, r in zip(x, a))
    path.write_text(head + "\n" + body + "\n")


def tile(st: dict, k: int) -> dict:
    """The periodic state repeated k times along each axis: k^D N particles in a box of side
    kL. With the Lees–Edwards offset δ, the copy j boxes up sits at x + jδ and the big box's
    offset is kδ, so that every copy keeps its contacts and forces."""
    x, a, L, off = st["positions"], st["radii"], st["box_length"], st["offset"]
    D = x.shape[1]
    out = []
    for idx in np.ndindex(*(k,) * D):
        shift = np.array(idx, dtype=float) * L
        shift[0] += idx[1] * off
        out.append(x + shift)
    pos = np.concatenate(out)
    pos[:, 0] %= k * L
    return dict(positions=pos, radii=np.tile(a, k**D), box_length=k * L, offset=(k * off) % (k * L))


def state(dim: int, n: int, p: float, seed: int = 1) -> dict:
    path = STATES / f"{dim}d_n{n}_p{p:g}_seed{seed}.txt"
    if not path.exists():
        t0 = time.perf_counter()
        sim = asm_rs.Simulation.prepare(dim=dim, n=n, pressure=p, seed=seed, max_compression_rate=1.0,
                                        equilibration_strain=EQUILIBRATION[dim])
        write_state(path, sim)
        print(f"  prepared and recorded {path.name} in {time.perf_counter() - t0:.0f} s")
    return read_state(path)


def shear(st: dict, p: float, strain: float, solver: str) -> tuple[float, int, dict]:
    sim = asm_rs.Simulation.from_state(st["positions"], st["radii"], st["box_length"],
                                       lees_edwards_offset=st["offset"], ensemble="pressure",
                                       pressure=p, max_compression_rate=10.0, solver=solver)
    s0 = sim.stats()
    t0 = time.perf_counter()
    sim.run(strain)
    wall = time.perf_counter() - t0
    s1 = sim.stats()
    return wall, s1["collisions"] - s0["collisions"], {k: s1[k] - s0[k] for k in s1}


def policies(name: str, dim: int, n: int, p: float, strain: float, tiled_from: int = 0) -> None:
    if tiled_from:
        st = tile(state(dim, tiled_from, p), round((n / tiled_from) ** (1 / dim)))
        origin = f"the recorded N={tiled_from} state tiled to N={len(st['radii'])}"
    else:
        st, origin = state(dim, n, p), "the recorded state"
    print(f"{name}: D={dim} N={n} p={p:g}, {strain} strain from {origin}")
    print(f"  {'policy':>9} {'collisions':>10} {'time [s]':>9} {'collisions/s':>12} "
          f"{'numeric/coll':>12} {'solves/coll':>11} {'PCG it/coll':>11}")
    base = None
    for solver in ("refactor", "reuse", "pcg"):
        wall, coll, st_ = shear(st, p, strain, solver)
        rate = coll / wall
        base = base or rate
        print(f"  {solver:>9} {coll:>10} {wall:>9.2f} {rate:>12.1f} "
              f"{st_['numeric_factorizations'] / coll:>12.2f} {st_['solves'] / coll:>11.1f} "
              f"{st_['pcg_iterations'] / coll:>11.1f}   ({rate / base:.2f}x refactor)")


def scaling(ns: list[int], p: float, prepare_max: int) -> None:
    print(f"cost per unit strain against N (2D, p={p:g}, default policy; N > {prepare_max}: the "
          f"N = {prepare_max} state tiled)")
    print(f"  {'N':>6} {'strain':>8} {'collisions':>10} {'time [s]':>9} {'s per strain':>12} "
          f"{'collisions/strain':>17}")
    cost = []
    for n in ns:
        st = state(2, n, p) if n <= prepare_max else tile(state(2, prepare_max, p), round(math.sqrt(n / prepare_max)))
        strain = 600 / (42.0 * n)
        wall, coll, _ = shear(st, p, strain, "pcg")
        cost.append(wall / strain)
        print(f"  {n:>6} {strain:>8.5f} {coll:>10} {wall:>9.2f} {wall / strain:>12.1f} {coll / strain:>17.0f}")
    a, _ = np.polyfit(np.log(ns), np.log(cost), 1)
    print(f"  fitted: cost per unit strain ∝ N^{a:.2f} over N = {ns[0]}…{ns[-1]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strain-b1", type=float, default=0.002)
    ap.add_argument("--strain-b2", type=float, default=0.0002)
    ap.add_argument("--scaling", default="256,512,1024,4096,16384")
    ap.add_argument("--prepare-max", type=int, default=1024,
                    help="largest N prepared from random; larger ones tile this state")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-policies", action="store_true")
    args = ap.parse_args()
    if not args.skip_policies:
        policies("B1", 2, 1024, 100.0, args.strain_b1)
        policies("B2", 3, 2048, 1000.0, args.strain_b2, tiled_from=256)
    if not args.skip_scaling:
        scaling([int(v) for v in args.scaling.split(",")], 100.0, args.prepare_max)


if __name__ == "__main__":
    main()
