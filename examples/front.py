"""What accuracy costs in time, method against method: exact events (with their own knobs),
fixed strain steps of hard contacts, and soft contacts, from one prepared state.

    python examples/front.py [--dim 2] [--n 1024] [--pressure 100] [--strain 0.05] [--jobs 2]
    python examples/front.py --scaling [--sizes 256 1024 4096 16384]
    python examples/front.py --handover [--n 256] [--seeds 1 2 3 4]
    python examples/front.py --presets
    python examples/front.py --step-solvers

The front: every setting starts from the recorded state (`rust/asm-core/benches/states/`,
prepared and recorded if missing), shears 2/p of transient, then the measured window. It
reports the wall time per unit strain of the window; the deviation of the means of φ, μ, z,
δz and ⟨V_na²⟩ per particle from the tightest exact run, in that run's standard errors over
five strain blocks; the small-force exponent θ (rattler-free forces pooled over the samples,
its error the bootstrap's); and the trajectory error: the largest particle displacement
from the tightest exact run after 0.1/p of strain, and for exact runs the largest error of
the first 20 collisions' strains and v_coll. Then the cheapest setting of each method within
1 and within 3 standard errors on every mean, with its speed-up over the default, and one
Pareto PNG per observable. Settings run `--jobs` at a time, one process each.

`--scaling`: the time per unit strain against N (2D p = 100; the recorded N = 256 and 1024
states, N = 4096 and 16384 the N = 1024 state tiled) of the three methods at the settings of
their 3-SE line in the front (exact `fast`, `--step`, `--stiffness`), one after another, with
fitted exponents. With `--dim 3` (`--pressure` 100 or 1000): the recorded 3D states, N = 256
and the seed's N = 2000, whether fixed steps make a cheaper equilibration there.

`--presets`: the exact engine's `balanced` (the default) and `fast` presets on the recorded
3D N = 2000 states at p = 100 and 1000, in turn, twice: collisions per second and the work
per collision (solve pairs, numeric factorisations, steps) over 0.04/p strain after 0.01/p.

`--step-solvers`: fixed steps with the `reuse` and `pcg` solver policies on the recorded
states (2D N = 1024 and 4096, p = 100; 3D N = 256 and 2000, p = 100 and 1000; dγ = 1e-2/p),
in turn, twice: the time and the numeric factorisations, solve pairs and CG iterations a
step, and φ at the end (the same trajectory).

`--handover`: prepared from random, equilibrated by exact events, or by fixed steps and then
handed over to exact events (`prepare.equilibration_integrator = "steps"`), the same strain,
several seeds; then the same exact run from each: the means of both, with the difference in
standard errors over seeds. Needs matplotlib for the PNGs (``pip install -e .[plot]``).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from typing import Any
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import asm_rs
from asm_rs import analysis

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import state, tile  # noqa: E402

TIGHTEST = dict(max_step=0.01, trajectory_tol=1e-7, max_displacement=0.005, event_tol=1e-12,
                force_tol=1e-11, projection_tol=1e-14, solver_tol=1e-15)
OBSERVABLES = ["phi", "mu", "z", "delta_z", "vna2"]
LABELS = {"phi": "φ", "mu": "μ", "z": "z", "delta_z": "δz", "vna2": "⟨V_na²⟩", "theta": "θ"}
BLOCKS = 5
FIRST = 20


def settings(p: float) -> dict[str, dict]:
    """name -> Simulation.from_state keywords. Soft stiffnesses span p/k = 1e-1 … 1e-5."""
    s: dict[str, dict] = {"exact, tightest": dict(accuracy=TIGHTEST)}
    for preset in ("exact", "balanced", "fast"):
        s[f"exact, {preset}"] = dict(accuracy=preset)
    s["exact, trajectory_tol=1e-3"] = dict(accuracy=dict(trajectory_tol=1e-3))
    for h in (1e-3, 1e-4, 1e-5, 1e-6):
        s[f"steps, dγ={h:g}"] = dict(integrator="steps", accuracy=dict(step=h))
    for ratio in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5):
        s[f"soft, p/k={ratio:g}"] = dict(model="soft", stiffness=p / ratio)
    return s


def method(name: str) -> str:
    return name.split(",")[0]


def simulation(st: dict, p: float, kw: dict) -> asm_rs.Simulation:
    return asm_rs.Simulation.from_state(st["positions"], st["radii"], st["box_length"], lees_edwards_offset=st["offset"],
                                        ensemble="pressure", pressure=p, max_compression_rate=10.0, **kw)


def sample(sim: asm_rs.Simulation) -> tuple[dict[str, float], np.ndarray]:
    """The observables of one state, and its rattler-free forces."""
    c = sim.contacts
    co = analysis.delta_z(sim.n, c, sim.dim)
    rat = sim.rattlers()
    keep = ~(rat[c[:, 0]] | rat[c[:, 1]]) if len(c) else np.zeros(0, bool)
    obs = dict(phi=sim.packing_fraction, mu=sim.shear_stress / sim.pressure, z=co.z,
               delta_z=co.delta_z if co.delta_z is not None else math.nan,
               vna2=float(np.sum(sim.nonaffine_velocities**2)) / sim.n)
    return obs, sim.forces[keep]


def measure(job: tuple[str, dict, dict, float, float, int]) -> dict:
    """One setting: the trajectory over 0.1/p, then transient and the sampled window."""
    name, kw, st, p, strain, samples = job
    sim = simulation(st, p, kw)
    sim.run(0.1 / p)
    traj = sim.positions
    first = []
    if sim.exact_events:
        ev = sim.events().to_pydict()
        first = [(ev["strain"][j], ev["i"][j], ev["k"][j], ev["v_coll"][j])
                 for j in range(len(ev["kind"])) if ev["kind"][j] == "collision"][:FIRST]
    sim.run(2.0 / p - 0.1 / p)
    series: dict[str, list[float]] = {k: [] for k in ["strain", *OBSERVABLES]}
    forces = []
    wall = 0.0
    for _ in range(samples):
        t0 = time.perf_counter()
        sim.run(strain / samples)
        wall += time.perf_counter() - t0
        obs, f = sample(sim)
        series["strain"].append(sim.strain)
        for k in OBSERVABLES:
            series[k].append(obs[k])
        forces.append(f / sim.pressure)
    return dict(name=name, wall=wall, per_strain=wall / strain, series={k: np.array(v) for k, v in series.items()},
                forces=np.concatenate(forces), traj=traj, box=sim.box_length, first=first,
                overlap=sim.max_overlap, stats=sim.stats())


def block_stats(series: dict[str, np.ndarray], key: str) -> tuple[float, float]:
    """Mean and standard error over BLOCKS strain blocks."""
    labels = analysis.strain_blocks(series["strain"], BLOCKS)
    v = series[key]
    means = np.array([v[labels == b].mean() for b in range(BLOCKS)])
    return float(v.mean()), float(means.std(ddof=1) / math.sqrt(BLOCKS))


def theta(forces: np.ndarray) -> tuple[float, float]:
    t = analysis.small_force_exponent(forces, n_boot=300).to_pylist()[0]
    return t["exponent"], (t["exponent_high"] - t["exponent_low"]) / (2 * 1.96)


def displacement(a: np.ndarray, b: np.ndarray, box: float) -> float:
    d = a - b
    return float(np.abs(d - box * np.round(d / box)).max())


def event_errors(first: list, ref: list) -> tuple[float, float, int]:
    """Largest |Δγ| and |Δv_coll|/|v_coll| over the leading collisions that hit the same pairs
    in the same order as the reference's, and how many did."""
    dg = dv = 0.0
    n = 0
    for a, b in zip(first, ref):
        if (a[1], a[2]) != (b[1], b[2]):
            break
        dg, dv, n = max(dg, abs(a[0] - b[0])), max(dv, abs(a[3] - b[3]) / abs(b[3])), n + 1
    return dg, dv, n


def front(args: argparse.Namespace) -> None:
    t0 = time.perf_counter()
    p = args.pressure
    st = state(args.dim, args.n, p)
    jobs = [(name, kw, st, p, args.strain, args.samples) for name, kw in settings(p).items()
            if args.only is None or any(o in name for o in args.only)]
    # the longest first (rough seconds at N = 1024: soft ∝ k, steps ∝ 1/dγ, exact ~100)
    jobs.sort(key=lambda j: -(0.01 * j[1]["stiffness"] / p if "stiffness" in j[1]
                              else 3e-4 / j[1]["accuracy"]["step"] if "integrator" in j[1] else 100.0))
    print(f"front: D={args.dim} N={args.n} p={p:g}, transient {2 / p:g} + window {args.strain} strain, "
          f"{len(jobs)} settings, {args.jobs} at a time", flush=True)
    results = {}
    with ProcessPoolExecutor(args.jobs) as pool:
        for r in pool.map(measure, jobs):
            results[r["name"]] = r
            print(f"  {r['name']:28s} {r['per_strain']:9.1f} s per unit strain", flush=True)
    ref = results["exact, tightest"]
    base = results["exact, balanced"]["per_strain"]
    th_ref, th_se = theta(ref["forces"])
    rows: list[dict[str, Any]] = []
    for name in settings(p):
        if name not in results:
            continue
        r = results[name]
        row: dict = dict(setting=name, method=method(name), s_per_strain=r["per_strain"],
                         speedup=base / r["per_strain"])
        worst = 0.0
        for k in OBSERVABLES:
            m_ref, se = block_stats(ref["series"], k)
            m, _ = block_stats(r["series"], k)
            row[k] = m
            row[f"d_{k}"] = abs(m - m_ref) / se
            worst = max(worst, row[f"d_{k}"])
        row["worst"] = worst
        th, _ = theta(r["forces"])
        row["theta"], row["d_theta"] = th, abs(th - th_ref) / th_se
        row["traj"] = displacement(r["traj"], ref["traj"], r["box"])
        dg, dv, n = event_errors(r["first"], ref["first"]) if r["first"] else (math.nan, math.nan, 0)
        row["first_strain"], row["first_vcoll"], row["first_matched"] = dg, dv, n
        row["max_overlap"] = r["overlap"]
        rows.append(row)
    tag = f"{args.dim}d_n{args.n}_p{p:g}"
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / f"front_{tag}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    head = ["setting", "s / strain", "speed-up", *(f"Δ{LABELS[k]} [SE]" for k in OBSERVABLES), "θ", "Δθ [SE]",
            "trajectory err", "first events Δγ, Δv/v (matched)", "max overlap"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        ev = (f"{row['first_strain']:.1e}, {row['first_vcoll']:.1e} ({row['first_matched']})"
              if row["first_matched"] else "–")
        cells = [row["setting"], f"{row['s_per_strain']:.1f}", f"{row['speedup']:.2f}"]
        cells += [f"{row[f'd_{k}']:.1f}" for k in OBSERVABLES]
        cells += [f"{row['theta']:.3f}", f"{row['d_theta']:.1f}", f"{row['traj']:.1e}", ev, f"{row['max_overlap']:.1e}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Reference: exact, tightest ({ref['per_strain']:.1f} s per unit strain); θ = {th_ref:.3f} ± {th_se:.3f}.",
              "", "| method | within 1 SE on every mean | speed-up | within 3 SE | speed-up |", "|---|---|---:|---|---:|"]
    for how in ("exact", "steps", "soft"):
        cells = [how]
        for bound in (1.0, 3.0):
            ok = [r for r in rows if r["method"] == how and r["worst"] <= bound and r["setting"] != "exact, tightest"]
            best = min(ok, key=lambda r: r["s_per_strain"]) if ok else None
            cells += [best["setting"], f"{best['speedup']:.2f}"] if best else ["none", "–"]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (args.out / f"front_{tag}.md").write_text(table + "\n")
    print(table)
    plot_front(rows, args.out, tag, f"D={args.dim}, N={args.n}, p={p:g}: {args.strain} strain after {2 / p:g}")
    print(f"wrote {args.out}/front_{tag}.md, .csv and PNGs in {time.perf_counter() - t0:.0f} s")


def plot_front(rows: list[dict], out: Path, tag: str, title: str) -> None:
    """One Pareto plot per observable: time per unit strain against the deviation."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plots (pip install -e .[plot])")
        return
    style = {"exact": ("o", "C0"), "steps": ("s", "C1"), "soft": ("^", "C2")}
    for k in [*OBSERVABLES, "theta"]:
        fig, ax = plt.subplots(figsize=(6.4, 4.6))
        for m, (marker, colour) in style.items():
            pts = [r for r in rows if r["method"] == m]
            ax.plot([r["s_per_strain"] for r in pts], [max(r[f"d_{k}"], 1e-2) for r in pts], marker=marker,
                    color=colour, ls="-" if m != "exact" else "none", label=m)
            for r in pts:
                ax.annotate(r["setting"].split(", ")[1], (r["s_per_strain"], max(r[f"d_{k}"], 1e-2)), fontsize=6,
                            xytext=(3, 3), textcoords="offset points")
        for bound in (1, 3):
            ax.axhline(bound, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per unit strain [s]")
        ax.set_ylabel(f"|Δ{LABELS[k]}| from the tightest exact run [SE]")
        ax.set_title(f"{LABELS[k]}: {title}", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(out / f"front_{tag}_{k}.png", dpi=120)
        plt.close(fig)


def scaling(args: argparse.Namespace) -> None:
    """Time per unit strain against N for the three methods at their given settings."""
    if args.dim == 3:  # the recorded states: N = 256 and the seed's N = 2000
        p, sizes = args.pressure, [256, 2000]
        exact_strain, steps = 0.004 * 100.0 / p, 20  # a few hundred collisions; a step ≈ 2 s at N = 2000

        def load(n: int) -> dict:
            return state_3d_n2000(p) if n == 2000 else state(3, n, p)
    else:
        p, sizes, steps, exact_strain = 100.0, args.sizes, 100, 0.05
        base = state(2, 1024, p)

        def load(n: int) -> dict:
            return state(2, n, p) if n <= 1024 else tile(base, round(math.sqrt(n / 1024)))
    methods: dict[str, dict[str, Any]] = {"exact, fast": dict(accuracy="fast"), f"steps, dγ={args.step:g}": dict(integrator="steps", accuracy=dict(step=args.step)),
               f"soft, p/k={p / args.stiffness:g}": dict(model="soft", stiffness=args.stiffness)}
    rows = []
    for n in sizes:
        st = load(n)
        row = dict(n=n)
        for name, kw in methods.items():
            sim = simulation(st, p, kw)
            # about as many collisions (exact: ∝ N per unit strain), steps (after half as many) or
            # soft steps (their length is 1/(2 k z_max): about 2000) at every N
            strain = {"exact": exact_strain * 256 / n, "steps": steps * args.step, "soft": 200.0 / args.stiffness}[method(name)]
            row[name] = timed(sim, 0.5 * strain, strain)[0] / strain
        print(f"  N={n:6d} " + "  ".join(f"{k}: {v:10.1f} s" for k, v in row.items() if k != "n"), flush=True)
        rows.append(row)
    lines = ["| N | " + " | ".join(f"{k} [s / strain]" for k in methods) + " |", "|---:|" + "---:|" * len(methods)]
    lines += ["| " + " | ".join([str(r["n"]), *(f"{r[k]:.1f}" for k in methods)]) + " |" for r in rows]
    ns = np.array([r["n"] for r in rows], float)
    fits = {k: np.polyfit(np.log(ns), np.log([r[k] for r in rows]), 1)[0] for k in methods}
    lines += ["", "Fitted exponents (cost per unit strain ∝ N^a): " + "; ".join(f"{k}: a = {a:.2f}" for k, a in fits.items())]
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / ("scaling.md" if args.dim == 2 else f"scaling_3d_p{p:g}.md")).write_text(table + "\n")
    print(table)


def state_3d_n2000(p: float) -> dict:
    """The recorded 3D N = 2000 state at p = 100, or the one prepared near jamming (seed 8) at 1000."""
    return state(3, 2000, p) if p == 100.0 else state(3, 2000, p, seed=8, start="near_jamming")


def timed(sim: asm_rs.Simulation, warm: float, strain: float) -> tuple[float, dict, dict]:
    """Wall time of ``strain`` after ``warm`` of shear, and the work counters before and after."""
    sim.run(warm)
    s0, t0 = sim.stats(), time.perf_counter()
    sim.run(strain)
    return time.perf_counter() - t0, s0, sim.stats()


def step_solvers(args: argparse.Namespace) -> None:
    """Fixed steps by `reuse` and by `pcg` (CG on a factor of the same step's positions only)."""
    cases = [("2D", 1024, 100.0, lambda: state(2, 1024, 100.0)), ("2D", 4096, 100.0, lambda: tile(state(2, 1024, 100.0), 2)),
             ("3D", 256, 100.0, lambda: state(3, 256, 100.0)), ("3D", 256, 1000.0, lambda: state(3, 256, 1000.0)),
             ("3D", 2000, 100.0, lambda: state_3d_n2000(100.0)), ("3D", 2000, 1000.0, lambda: state_3d_n2000(1000.0))]
    lines = ["| state | p | dγ | solver | ms / step | numeric | solve pairs | CG iterations | φ after |",
             "|---|---:|---:|---|---:|---:|---:|---:|---:|"]
    for dim, n, p, load in cases:
        st, h = load(), 1e-2 / p
        steps = 20 if n >= 2000 else 40
        for _ in range(2):  # in turn, twice: the machine's speed drifts
            for solver in ("reuse", "pcg"):
                sim = simulation(st, p, dict(integrator="steps", accuracy=dict(step=h, solver=solver)))
                dt, s0, s1 = timed(sim, 3 * h, steps * h)
                per = {k: (s1[k] - s0[k]) / steps for k in ("numeric_factorizations", "solves", "pcg_iterations")}
                lines.append(f"| {dim} N = {n} | {p:g} | {h:g} | {solver} | {1e3 * dt / steps:.1f} | {per['numeric_factorizations']:.2f} | "
                             f"{per['solves']:.1f} | {per['pcg_iterations']:.2f} | {sim.packing_fraction:.8f} |")
                print(lines[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "step_solvers.md").write_text("\n".join(lines) + "\n")


def presets(args: argparse.Namespace) -> None:
    """Collisions per second and work per collision of the exact engine's presets, 3D N = 2000."""
    lines = ["| p | preset | collisions | s | collisions/s | solve pairs | numeric | steps | time per collision [solve pairs] |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for p in (100.0, 1000.0):
        st = state_3d_n2000(p)
        strain = 0.04 / p
        for _ in range(2):  # in turn, twice: the machine's speed drifts
            for preset in ("balanced", "fast"):
                sim = simulation(st, p, dict(accuracy=preset))
                dt, s0, s1 = timed(sim, 0.25 * strain, strain)
                pair = sim.floor()["solve_pair_seconds"]  # the floor's solve pair, timed right after
                c = s1["collisions"] - s0["collisions"]
                per = {k: (s1[k] - s0[k]) / c for k in ("solves", "numeric_factorizations", "steps")}
                lines.append(f"| {p:g} | {preset} | {c} | {dt:.1f} | {c / dt:.2f} | {per['solves']:.1f} | "
                             f"{per['numeric_factorizations']:.2f} | {per['steps']:.2f} | {dt / c / pair:.0f} |")
                print(lines[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "presets_3d_n2000.md").write_text("\n".join(lines) + "\n")


def handover_run(job: tuple[int, str, int, int, float, float, float, float]) -> dict:
    seed, how, dim, n, p, equilibration, strain, step = job
    t0 = time.perf_counter()
    kw: dict[str, Any] = dict(integrator="steps", accuracy=dict(step=step)) if how == "steps" else {}
    sim = asm_rs.Simulation.prepare(dim=3 if dim == 3 else 2, n=n, pressure=p, seed=seed, equilibration_strain=equilibration,
                                    max_compression_rate=1.0, **kw)
    if how == "steps":
        sim.to_exact()
    prep = time.perf_counter() - t0
    samples = 50
    series: dict[str, list[float]] = {k: [] for k in OBSERVABLES}
    for _ in range(samples):
        sim.run(strain / samples)
        obs, _ = sample(sim)
        for k in OBSERVABLES:
            series[k].append(obs[k])
    ev = sim.events().to_pydict()
    coll = [i for i, k in enumerate(ev["kind"]) if k == "collision"]
    # δz is undefined in a sample whose every particle is a rattler (no rigid cluster: small N
    # near jamming); such samples are left out of its mean and counted
    means = {k: float(np.nanmean(v)) for k, v in series.items()}
    means["no_rigid_cluster"] = float(np.mean(np.isnan(series["delta_z"])))
    means["f_coll"] = float(np.mean([ev["f_coll"][i] for i in coll]))
    means["omega_c"] = float(np.mean([ev["omega_c"][i] for i in coll]))
    return dict(seed=seed, how=how, prepare_s=prep, means=means)


def handover(args: argparse.Namespace) -> None:
    p, n = args.pressure, args.n
    jobs = [(s, how, args.dim, n, p, args.equilibration, args.strain, args.step) for s in args.seeds for how in ("events", "steps")]
    print(f"handover: {args.dim}D N={n} p={p:g}, equilibration {args.equilibration} strain by exact events or by steps "
          f"dγ = {args.step:g} then the hand-over; {args.strain} strain of exact events after; seeds {args.seeds}", flush=True)
    with ProcessPoolExecutor(args.jobs) as pool:
        res = list(pool.map(handover_run, jobs))
    keys = [*OBSERVABLES, "f_coll", "omega_c"]
    lines = ["| observable | exact equilibration | steps equilibration, handed over | difference [SE] |", "|---|---:|---:|---:|"]
    for k in keys:
        a = np.array([r["means"][k] for r in res if r["how"] == "events"])
        b = np.array([r["means"][k] for r in res if r["how"] == "steps"])
        se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        lines.append(f"| {LABELS.get(k, k)} | {a.mean():.5g} ± {a.std(ddof=1) / math.sqrt(a.size):.2g} | "
                     f"{b.mean():.5g} ± {b.std(ddof=1) / math.sqrt(b.size):.2g} | {abs(a.mean() - b.mean()) / se:.1f} |")
    t = {how: np.mean([r["prepare_s"] for r in res if r["how"] == how]) for how in ("events", "steps")}
    none = {how: np.mean([r["means"]["no_rigid_cluster"] for r in res if r["how"] == how]) for how in ("events", "steps")}
    if any(none.values()):
        lines += ["", f"Samples without a rigid cluster (every particle a rattler; left out of δz): exact {100 * none['events']:.1f} %, "
                  f"steps {100 * none['steps']:.1f} %."]
    lines += ["", f"Preparation and equilibration, mean wall time per seed: exact {t['events']:.1f} s, steps {t['steps']:.1f} s "
              f"({t['events'] / t['steps']:.1f}× faster)."]
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"handover_{args.dim}d_n{n}_p{p:g}.md").write_text(table + "\n")
    print(table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--pressure", type=float, default=100.0)
    ap.add_argument("--strain", type=float, default=None)
    ap.add_argument("--samples", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", nargs="*", default=None, help="settings whose names contain one of these")
    ap.add_argument("--scaling", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="*", default=[256, 1024, 4096, 16384])
    ap.add_argument("--step", type=float, default=1e-4, help="--scaling and --handover: the steps' dγ")
    ap.add_argument("--stiffness", type=float, default=1e7, help="--scaling: the soft model's k")
    ap.add_argument("--handover", action="store_true")
    ap.add_argument("--presets", action="store_true")
    ap.add_argument("--step-solvers", action="store_true")
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3, 4])
    ap.add_argument("--equilibration", type=float, default=0.3)
    ap.add_argument("--out", type=Path, default=Path("docs/front"))
    args = ap.parse_args()
    if args.scaling:
        scaling(args)
    elif args.presets:
        presets(args)
    elif args.step_solvers:
        step_solvers(args)
    elif args.handover:
        args.n, args.strain = args.n or 256, args.strain or 0.3
        handover(args)
    else:
        args.n, args.strain = args.n or 1024, args.strain or 0.05
        front(args)


if __name__ == "__main__":
    main()
