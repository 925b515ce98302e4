"""What accuracy costs in time: one state, one strain window, one setting of the accuracy
knobs after another, each measured against the tightest setting.

    python examples/accuracy.py [--dim 2] [--n 256] [--pressure 100] [--strain 0.1]
                                [--out docs/accuracy]

For each setting it prints (and writes as Markdown and CSV) the wall time of the run; the
largest overlap seen at the samples [diameters]; the force-balance residual max|S V| /
max|V_na| (contact velocities, which the exact solution makes 0); the power-balance error
| |V_na|² − (σ − κ D p) Ω | / |V_na|²; and how far the means of φ, σ, z, f_coll and Ω_c move
from the tightest setting, in units of their standard error there. It also draws the Pareto
plot (time against error) as PNG. Needs matplotlib (``pip install -e .[plot]``).
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import numpy as np

import asm_rs

DEFAULT = asm_rs.accuracy_preset("balanced")

#: name -> changes from the default knobs
SETTINGS: dict[str, dict[str, float]] = {
    "tightest": dict(max_step=0.01, trajectory_tol=1e-7, max_displacement=0.005, event_tol=1e-12,
                     force_tol=1e-11, projection_tol=1e-14, solver_tol=1e-15),
    "exact (preset)": dict(asm_rs.accuracy_preset("exact")),
    "balanced (preset, default)": {},
    "fast (preset)": dict(asm_rs.accuracy_preset("fast")),
    "trajectory_tol=1e-6": dict(trajectory_tol=1e-6),
    "trajectory_tol=1e-4": dict(trajectory_tol=1e-4),
    "trajectory_tol=1e-2": dict(trajectory_tol=1e-2),
    "event_tol=1e-8": dict(event_tol=1e-8),
    "event_tol=1e-6": dict(event_tol=1e-6),
    "force_tol=1e-7": dict(force_tol=1e-7),
    "force_tol=1e-5": dict(force_tol=1e-5),
    "projection_tol=1e-11": dict(projection_tol=1e-11),
    "solver_tol=1e-12": dict(solver_tol=1e-12),
    "solver_tol=1e-10": dict(solver_tol=1e-10),
    "max_displacement=0.1": dict(max_displacement=0.1),
    "max_step=0.2": dict(max_step=0.2, max_displacement=0.1),
}


def max_overlap(sim: asm_rs.Simulation) -> float:
    """Largest overlap of any pair [mean diameters], by brute force with Lees–Edwards images."""
    x, a, L, off = sim.positions, sim.radii, sim.box_length, sim.lees_edwards_offset
    d = x[None, :, :] - x[:, None, :]
    shift = np.round(d[..., 1] / L)
    d[..., 0] -= shift * off
    d[..., 1] -= shift * L
    d[..., 0] -= L * np.round(d[..., 0] / L)
    if x.shape[1] == 3:
        d[..., 2] -= L * np.round(d[..., 2] / L)
    r = np.sqrt((d**2).sum(-1))
    np.fill_diagonal(r, np.inf)
    return float(np.max(a[:, None] + a[None, :] - r)) / (2 * a.mean())


def contact_velocity(sim: asm_rs.Simulation) -> float:
    """Largest normal velocity of a contact, (S V_na)_c + γ_c + κ r_c, which the exact solution
    makes 0 (γ_c = r_c n_x n_y is the affine shear rate of the pair, κ r_c its dilation)."""
    S = sim.constraint_matrix().tocsr()
    D = sim.positions.shape[1]
    c = sim.contacts
    r = sim.radii[c[:, 0]] + sim.radii[c[:, 1]]
    k = c[:, 1] * D
    n = np.stack([np.asarray(S[np.arange(len(c)), k + x]).ravel() for x in range(D)], axis=1)
    u = S @ sim.nonaffine_velocities.ravel() + r * n[:, 0] * n[:, 1] + sim.dilation_rate * r
    return float(np.max(np.abs(u), initial=0.0))


def measure(state: dict, knobs: dict, strain: float, samples: int) -> dict:
    acc = {**DEFAULT, **knobs}
    sim = asm_rs.Simulation.from_state(
        state["positions"], state["radii"], state["box_length"],
        lees_edwards_offset=state["offset"], ensemble="pressure", pressure=state["pressure"],
        max_compression_rate=10.0, accuracy=acc,
    )
    D = sim.positions.shape[1]
    wall, overlap, residual, power = 0.0, -math.inf, 0.0, 0.0
    phi, sigma, z = [], [], []
    for _ in range(samples):
        t0 = time.perf_counter()
        sim.run(strain / samples)
        wall += time.perf_counter() - t0
        overlap = max(overlap, max_overlap(sim))
        vna = sim.nonaffine_velocities
        residual = max(residual, contact_velocity(sim) / float(np.max(np.abs(vna))))
        omega = sim.box_length**D
        pw = float(np.sum(vna**2))
        work = (sim.shear_stress - sim.dilation_rate * D * sim.pressure) * omega
        power = max(power, abs(pw - work) / pw)
        phi.append(sim.packing_fraction)
        sigma.append(sim.shear_stress)
        z.append(2 * len(sim.contacts) / sim.positions.shape[0])
    ev = sim.events().to_pydict()
    coll = [k == "collision" for k in ev["kind"]]
    f_coll = np.array([f for f, c in zip(ev["f_coll"], coll) if c])
    omega_c = np.array([o for o, c in zip(ev["omega_c"], coll) if c])
    return dict(
        wall=wall, collisions=int(sum(coll)), overlap=overlap, residual=residual, power=power,
        series=dict(phi=np.array(phi), sigma=np.array(sigma), z=np.array(z), f_coll=f_coll,
                    omega_c=omega_c),
    )


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Time against the largest overlap and against the largest shift of a mean, one marker
    per setting (legend below)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot (pip install -e .[plot])")
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    markers = "o^sDvP*Xh<>pd"
    for ax, key, label in [(axes[0], "max_overlap", "largest overlap [diameters]"),
                           (axes[1], "worst_shift_se", "largest shift of a mean from the tightest [standard errors]")]:
        for m, row in enumerate(rows):
            ax.scatter(float(row["wall_s"]), float(row[key]), marker=markers[m % len(markers)], s=45,
                       label=row["setting"])
        ax.set_xlabel("wall time of the window [s]")
        ax.set_ylabel(label)
        if key == "max_overlap":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=130)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--pressure", type=float, default=100.0)
    ap.add_argument("--strain", type=float, default=0.1)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("docs/accuracy"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    sim = asm_rs.Simulation.prepare(dim=args.dim, n=args.n, pressure=args.pressure, seed=args.seed,
                                    equilibration_strain=0.2)
    print(f"prepared D={args.dim} N={args.n} p={args.pressure} in {time.perf_counter() - t0:.1f} s; "
          f"window {args.strain} strain, {args.samples} samples")
    state = dict(positions=sim.positions, radii=sim.radii, box_length=sim.box_length,
                 offset=sim.lees_edwards_offset, pressure=args.pressure)
    results = {}
    for name, knobs in SETTINGS.items():
        results[name] = measure(state, knobs, args.strain, args.samples)
        r = results[name]
        print(f"  {name:28s} {r['wall']:7.2f} s  {r['collisions']:6d} collisions")
    ref = results["tightest"]["series"]
    rows = []
    for name, r in results.items():
        row = dict(setting=name, wall_s=r["wall"], collisions=r["collisions"],
                   collisions_per_s=r["collisions"] / r["wall"], max_overlap=r["overlap"],
                   force_residual=r["residual"], power_error=r["power"])
        worst = 0.0
        for key, ref_v in ref.items():
            v = r["series"][key]
            se = ref_v.std(ddof=1) / math.sqrt(len(ref_v)) if len(ref_v) > 1 else math.nan
            shift = abs(v.mean() - ref_v.mean()) / se if se > 0 else 0.0
            row[f"d_{key}_se"] = shift
            worst = max(worst, shift)
        row["worst_shift_se"] = worst
        rows.append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "accuracy.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = ["setting", "wall_s", "collisions_per_s", "max_overlap", "force_residual", "power_error",
            "d_phi_se", "d_sigma_se", "d_z_se", "d_f_coll_se", "d_omega_c_se"]
    head = ["setting", "time [s]", "collisions/s", "max overlap [d]", "force residual",
            "power error", "Δφ [SE]", "Δσ [SE]", "Δz [SE]", "Δf_coll [SE]", "ΔΩ_c [SE]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["setting"], f"{row['wall_s']:.2f}", f"{row['collisions_per_s']:.0f}"]
        cells += [f"{row[c]:.1e}" for c in cols[3:6]] + [f"{row[c]:.1f}" for c in cols[6:]]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (args.out / "accuracy.md").write_text(table + "\n")
    print(table)
    plot(rows, args.out / "pareto.png",
         f"accuracy against time: D={args.dim}, N={args.n}, p={args.pressure:g}, {args.strain} strain from one state")
    print(f"wrote {args.out}/accuracy.md, accuracy.csv, pareto.png in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
