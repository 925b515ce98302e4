"""Collisions per second of the default engine on the recorded states, its work per collision
against the floor, side by side with another build, and the cost per unit strain against N.

    python examples/bench.py [--baseline PYTHON] [--strain-b1 0.002] [--strain-3d 0.0001]
                             [--strain-b2 0.00005] [--repeat 5] [--policies]
                             [--scaling 256,512,1024,4096,16384] [--prepare-max 1024]
                             [--start compression|near_jamming] [--skip-scaling]

States (read from `rust/asm-core/benches/states/`; missing ones are prepared and recorded):
- B1: 2D, N = 1024, p = 100 (prepared, then 0.05 strain of shear);
- 3D N = 2000 p = 100: the recorded prepared state;
- 3D N = 2000 p = 1000: the recorded state prepared with `start="near_jamming"` (seed 8);
- B2: 3D, N = 2048, p = 1000, the recorded N = 256 state tiled 2×2×2 (its copies still collide
  nearly together over a short window, so its rate is optimistic).

Every collision computes its response (the default observables). `--baseline PYTHON` runs the
same measurement in that interpreter, whose `asm_rs` is another build (e.g. the default of an
earlier commit, installed into its own venv), one after the other in this run, and prints the
ratio of collisions per second; a state whose runs take under 10 s runs `--repeat` pairs (5),
each build in turn in its own process, and gives the median of the pairs' ratios. Work per
collision: pairs of triangular solves (PCG iterations and the border's set-up included),
numeric and symbolic factorisations, and trial steps (rejected ones included); beside them
the floor, one solve pair and one numeric factorisation of N on the same state
(`Simulation.floor`), and the time of a collision in solve pairs. The scaling part prepares
(or reads) 2D states at p = 100 for each N up to --prepare-max and tiles that one for larger
N, shears each by a strain that gives about 600 collisions, and fits cost per unit strain
∝ N^a.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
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


def state(dim: int, n: int, p: float, seed: int = 1, start: str = "compression", equilibration: float | None = None) -> dict:
    tag = "" if start == "compression" else f"_{start}"
    path = STATES / f"{dim}d_n{n}_p{p:g}_seed{seed}{tag}.txt"
    if not path.exists():
        t0 = time.perf_counter()
        sim = asm_rs.Simulation.prepare(dim=dim, n=n, pressure=p, seed=seed, max_compression_rate=1.0,
                                        equilibration_strain=EQUILIBRATION[dim] if equilibration is None else equilibration,
                                        start=start)
        write_state(path, sim)
        print(f"  prepared and recorded {path.name} in {time.perf_counter() - t0:.0f} s")
    return read_state(path)


def simulation(st: dict, p: float, solver: str | None = None) -> asm_rs.Simulation:
    kw = {} if solver is None else {"solver": solver}
    return asm_rs.Simulation.from_state(st["positions"], st["radii"], st["box_length"],
                                        lees_edwards_offset=st["offset"], ensemble="pressure",
                                        pressure=p, max_compression_rate=10.0, **kw)


def shear(st: dict, p: float, strain: float, solver: str | None = None) -> tuple[float, int, dict]:
    sim = simulation(st, p, solver)
    s0 = sim.stats()
    t0 = time.perf_counter()
    sim.run(strain)
    wall = time.perf_counter() - t0
    s1 = sim.stats()
    return wall, s1["collisions"] - s0["collisions"], {k: s1[k] - s0[k] for k in s1}


def load(spec: dict) -> dict:
    if spec.get("tiled_from"):
        base = state(spec["dim"], spec["tiled_from"], spec["p"])
        return tile(base, round((spec["n"] / spec["tiled_from"]) ** (1 / spec["dim"])))
    return state(spec["dim"], spec["n"], spec["p"], spec.get("seed", 1), spec.get("start", "compression"))


def measure(spec: dict) -> dict:
    """One build's run on one state: wall time, collisions and the work counters."""
    wall, coll, work = shear(load(spec), spec["p"], spec["strain"], spec.get("solver"))
    return {"wall": wall, "collisions": coll, "work": work}


def measure_with(python: str, spec: dict) -> dict:
    out = subprocess.run([python, __file__, "--worker", json.dumps(spec)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def floor(spec: dict) -> dict:
    return simulation(load(spec), spec["p"]).floor()


#: a state whose runs take less than this many seconds is run in several pairs (`--repeat`)
SHORT_RUN = 10.0


def rate(run: dict) -> float:
    return run["collisions"] / run["wall"]


def speed(name: str, spec: dict, baseline: str | None, repeat: int = 1) -> None:
    origin = (f"the recorded N={spec['tiled_from']} state tiled" if spec.get("tiled_from")
              else "the recorded state")
    print(f"{name}: D={spec['dim']} N={spec['n']} p={spec['p']:g}, {spec['strain']} strain from {origin}")
    fl = floor(spec)
    print(f"  floor: N_c = {fl['contacts']}, nnz(L) = {fl['nnz_factor']}, one solve pair "
          f"{fl['solve_pair_seconds'] * 1e6:.0f} us, one numeric factorisation "
          f"{fl['numeric_seconds'] * 1e3:.2f} ms (nested dissection {fl['order_seconds'] * 1e3:.1f} ms, "
          f"symbolic {fl['symbolic_seconds'] * 1e3:.2f} ms)")
    runs = [("this build", measure(spec))]
    ratios = []
    if baseline:
        runs.append(("baseline", measure_with(baseline, spec)))
        ratios.append(rate(runs[0][1]) / rate(runs[1][1]))
        # short runs are at the mercy of the machine's speed from one second to the next: more
        # pairs, each build in turn, and the median of the pairs' ratios
        if max(r["wall"] for _, r in runs) < SHORT_RUN:
            for _ in range(repeat - 1):
                a, b = measure_with(sys.executable, spec), measure_with(baseline, spec)
                ratios.append(rate(a) / rate(b))
    print(f"  {'build':>10} {'collisions':>10} {'time [s]':>9} {'coll/s':>8} "
          f"{'solve pairs':>11} {'numeric':>8} {'symbolic':>8} {'trials':>7} {'rejected':>8} "
          f"{'time/coll [solve pairs]':>23}")
    for label, r in runs:
        c, w = r["collisions"], r["work"]
        per = lambda k: w[k] / c
        t_coll = r["wall"] / c
        print(f"  {label:>10} {c:>10} {r['wall']:>9.2f} {c / r['wall']:>8.1f} "
              f"{per('solves'):>11.1f} {per('numeric_factorizations'):>8.2f} "
              f"{per('symbolic_factorizations'):>8.2f} "
              f"{(w['steps'] + w['rejected_steps']) / c:>7.2f} {per('rejected_steps'):>8.2f} "
              f"{t_coll / fl['solve_pair_seconds']:>23.0f}")
    if len(ratios) == 1:
        print(f"  this build / baseline: {ratios[0]:.2f}x collisions per second")
    elif ratios:
        print(f"  this build / baseline: {float(np.median(ratios)):.2f}x collisions per second, median of "
              f"{len(ratios)} pairs run in turn ({min(ratios):.2f}–{max(ratios):.2f}; the rows above are the first pair)")


def policies(name: str, spec: dict) -> None:
    print(f"{name}: every solver policy of this build")
    for solver in ("refactor", "reuse", "pcg"):
        wall, coll, w = shear(load(spec), spec["p"], spec["strain"], solver)
        print(f"  {solver:>9} {coll:>6} collisions {wall:>7.2f} s {coll / wall:>8.1f}/s  numeric "
              f"{w['numeric_factorizations'] / coll:.2f} symbolic {w['symbolic_factorizations'] / coll:.2f} "
              f"solve pairs {w['solves'] / coll:.1f}")


def scaling(ns: list[int], p: float, prepare_max: int, start: str) -> None:
    """With ``start = "near_jamming"`` every N up to prepare_max is prepared that way and
    equilibrated by 0.05 × 1024 / N strain (the same number of collisions per particle as
    the N = 1024 state's 0.05), so that large N become affordable to prepare."""
    print(f"cost per unit strain against N (2D, p={p:g}, default policy, start {start}; N > {prepare_max}: "
          f"the N = {prepare_max} state tiled)")
    print(f"  {'N':>6} {'strain':>8} {'collisions':>10} {'time [s]':>9} {'s per strain':>12} "
          f"{'collisions/strain':>17}")
    cost = []

    def prepared(n: int) -> dict:
        if start == "compression":
            return state(2, n, p)
        return state(2, n, p, start=start, equilibration=0.05 * 1024 / n)

    for n in ns:
        st = prepared(n) if n <= prepare_max else tile(prepared(prepare_max), round(math.sqrt(n / prepare_max)))
        strain = 600 / (42.0 * n)
        wall, coll, _ = shear(st, p, strain, "pcg")
        cost.append(wall / strain)
        print(f"  {n:>6} {strain:>8.5f} {coll:>10} {wall:>9.2f} {wall / strain:>12.1f} {coll / strain:>17.0f}")
    a, _ = np.polyfit(np.log(ns), np.log(cost), 1)
    print(f"  fitted: cost per unit strain ∝ N^{a:.2f} over N = {ns[0]}…{ns[-1]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", metavar="PYTHON", help="interpreter of another asm_rs build to run beside")
    ap.add_argument("--strain-b1", type=float, default=0.002)
    ap.add_argument("--strain-3d", type=float, default=0.0001)
    ap.add_argument("--strain-b2", type=float, default=0.00005)
    ap.add_argument("--repeat", type=int, default=5,
                    help=f"pairs of runs, each build in turn, for states whose runs take under {SHORT_RUN:g} s")
    ap.add_argument("--policies", action="store_true", help="also every solver policy of this build")
    ap.add_argument("--scaling", default="256,512,1024,4096,16384")
    ap.add_argument("--prepare-max", type=int, default=1024,
                    help="largest N prepared from random; larger ones tile this state")
    ap.add_argument("--start", default="compression", choices=["compression", "near_jamming"],
                    help="how the scaling's states are prepared")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(json.loads(args.worker))))
        return
    states = {
        "B1": dict(dim=2, n=1024, p=100.0, strain=args.strain_b1),
        "3D N=2000 p=100": dict(dim=3, n=2000, p=100.0, strain=args.strain_3d),
        "3D N=2000 p=1000": dict(dim=3, n=2000, p=1000.0, strain=args.strain_3d, seed=8, start="near_jamming"),
        "B2": dict(dim=3, n=2048, p=1000.0, strain=args.strain_b2, tiled_from=256),
    }
    if not args.skip_speed:
        for name, spec in states.items():
            speed(name, spec, args.baseline, args.repeat)
            if args.policies:
                policies(name, spec)
    if not args.skip_scaling:
        scaling([int(v) for v in args.scaling.split(",")], 100.0, args.prepare_max, args.start)


if __name__ == "__main__":
    main()
