"""The trajectory error of each accuracy preset, on the closed-form cases of DESIGN.md §3.

    python examples/trajectory_error.py

A touching pair rotating in shear (d = σ(cos θ, sin θ), cot θ = cot θ0 + γ, opening at
γ = −cot θ0) and a free pair brought into contact by the flow (collision and opening
strains in closed form), each run at a preset and, for the default, at other values of
``trajectory_tol`` (a build without it, run in its own interpreter, prints the presets). No ``max_step`` is set by hand. Prints, per setting: the largest
angle error of the rotating pair sampled every 0.05 strain, the error of its opening
strain, the errors of the free pair's collision and opening strains, and the steps taken
(rejected ones included).
"""

from __future__ import annotations

import numpy as np

import asm_rs

L = 10.0
THETA0 = 2.4


def rotating_pair(accuracy: dict[str, object]) -> tuple[float, float, int]:
    """(max angle error, opening-strain error, steps) of the rotating pair."""
    c = np.full(2, L / 2)
    d = np.array([np.cos(THETA0), np.sin(THETA0)])
    sim = asm_rs.Simulation.from_state(np.array([c - d / 2, c + d / 2]), [0.5, 0.5], L, accuracy=accuracy)
    g_open = -1.0 / np.tan(THETA0)
    err = 0.0
    while sim.strain + 0.05 < 0.95 * g_open:
        sim.run(0.05)
        p = sim.positions
        dx = p[1] - p[0]
        dx[0] -= L * round(dx[0] / L)
        theta = np.arctan2(dx[1], dx[0])
        exact = np.pi / 2 - np.arctan(1.0 / np.tan(THETA0) + sim.strain)
        err = max(err, abs(theta - exact))
    sim.run(g_open - sim.strain + 0.1)
    ev = sim.events().to_pylist()
    opening = [e["strain"] for e in ev if e["kind"] == "opening"]
    e_open = abs(opening[0] - g_open) if len(opening) == 1 else float("nan")
    st = sim.stats()
    return err, e_open, st["steps"] + st["rejected_steps"]


def free_pair(accuracy: dict[str, object]) -> tuple[float, float, int]:
    """(collision-strain error, opening-strain error, steps) of a free pair."""
    dx0, dy = -1.5, 0.8
    c = np.full(2, L / 2)
    d0 = np.array([dx0, dy])
    sim = asm_rs.Simulation.from_state(np.array([c - d0 / 2, c + d0 / 2]), [0.5, 0.5], L, accuracy=accuracy)
    h = np.sqrt(1.0 - dy**2)
    g_coll = (-h - dx0) / dy
    g_open = g_coll + h / dy
    try:
        sim.run(g_open + 0.1)
    except asm_rs.NumericalError as e:
        print(f"  (free pair: {e})")
        return float("nan"), float("nan"), 0
    ev = sim.events().to_pylist()
    kinds = [e["kind"] for e in ev]
    if kinds != ["collision", "opening"]:
        return float("nan"), float("nan"), 0
    st = sim.stats()
    return abs(ev[0]["strain"] - g_coll), abs(ev[1]["strain"] - g_open), st["steps"] + st["rejected_steps"]


def main() -> None:
    settings: list[tuple[str, dict[str, object]]] = [
        (name, dict(asm_rs.accuracy_preset(name))) for name in ("exact", "balanced", "fast")  # type: ignore[arg-type]
    ]
    base = dict(asm_rs.accuracy_preset("balanced"))
    # a build without the error control (run in its interpreter) has the presets only
    for tol in () if "trajectory_tol" not in base else (1e-3, 1e-4, 3e-5, 3e-6, 1e-6, 1e-7):
        settings.append((f"balanced, trajectory_tol={tol:g}", {**base, "trajectory_tol": tol}))
    header = ("setting", "trajectory_tol", "rotating: angle", "rotating: opening", "steps",
              "free: collision", "free: opening", "steps")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, acc in settings:
        e_th, e_open, n_rot = rotating_pair(acc)
        e_c, e_o, n_free = free_pair(acc)
        print(f"| {name} | {acc.get('trajectory_tol', '–')} | {e_th:.1e} | {e_open:.1e} | {n_rot} | {e_c:.1e} | {e_o:.1e} "
              f"| {n_free} |")


if __name__ == "__main__":
    main()
