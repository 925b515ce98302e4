"""Checks of one engine state against the model, shared by the hard-case and property
tests.

:func:`assert_physical` holds a state to the model: finite numbers; no pair overlapping
beyond round-off (all pairs, dense); every contact touching; f ≥ 0; the KKT conditions of
the ASM's QP on every touching pair, which certify that the velocities are its unique
solution (unique even where forces are not); on a singular N, forces of least norm; power balance Σ|V_na|² = −⟨f|γ + κr⟩; the
pressure target when the dilation rate is not at its cap; and, where the dense NNLS
reference can solve the state, its velocities.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import asm_rs
import dense

OVERLAP_TOL = 1e-9  # [sum of radii]; the engine's projection holds 1e-13 (README, accuracy knobs)


def assert_physical(sim: asm_rs.Simulation, *, max_rate: float = 0.1, vtol: float = 1e-8) -> dict:
    """Checks one state against the model and returns its snapshot.

    The KKT conditions of the ASM's QP (min ½|u|² [+ p*·κ] over u [and κ] with S u + γ + κr
    ≥ 0 on every touching pair) are checked with the engine's forces on all touching pairs:
    the QP is convex and strictly convex in u, so they certify that the engine's velocities
    are its unique solution. Where the dense NNLS reference can solve the state, its
    velocities are compared as well; it cannot when a loaded state of self-stress wraps the
    box (then γ + κr is in the range of S only through κ's round-off)."""
    s = dense.snapshot(sim)
    for key in ("positions", "forces", "velocities", "nonaffine"):
        assert np.all(np.isfinite(s[key])), key
    for key in ("pressure", "shear_stress", "kappa", "box_length", "offset"):
        assert math.isfinite(s[key]), key
    R, a, L, off = s["positions"], s["radii"], s["box_length"], s["offset"]
    assert dense.min_relative_gap(R, a, L, off) >= -OVERLAP_TOL
    c = s["contacts"]
    _, gaps, sig = dense.pair_gaps(R, a, L, off, c)
    assert np.all(np.abs(gaps) <= 1e-8 * sig)
    assert np.all(s["forces"] >= 0.0)
    # every touching pair, with the engine's force (0 where it has no contact)
    touching = dense.touching_pairs(R, a, L, off)
    keys, f, _ = dense.aligned_forces(c, s["forces"], touching, np.zeros(len(touching)))
    pairs = np.array(keys, dtype=np.int64).reshape(-1, 2)
    S, _, r, gamma = dense.build_S(R, a, L, off, pairs)
    u = s["nonaffine"].ravel()
    np.testing.assert_allclose(u, S.T @ f, rtol=0, atol=1e-10 * (np.abs(u).max(initial=0.0) + 1e-300))
    sv = S @ u
    w = sv + gamma + s["kappa"] * r
    # the solves hold w to solver_tol (1e-14) of the terms of that sum, which near jamming
    # are ~p times larger than w's natural scale |γ| (docs/algorithm.md, "LCP")
    terms = np.abs(sv) + np.abs(gamma) + np.abs(s["kappa"] * r)
    wscale = terms.max(initial=0.0) + 1e-300
    assert np.all(w >= -vtol * wscale), "a touching pair closes"
    assert np.all(np.abs(f * w) <= vtol * wscale * (np.abs(f).max(initial=0.0) + 1e-300))
    if s["ensemble"] == "pressure" and s["kappa"] > -0.999 * max_rate:
        assert s["pressure"] == pytest.approx(s["target_pressure"], rel=1e-8)
    # on a singular N, the least-norm forces (docs/algorithm.md, "Singular N"), against a dense basis of
    # the engine's network's states of self-stress
    Sc, _, rc, _ = dense.build_S(R, a, L, off, c)
    Z = dense.free_self_stresses(Sc, rc if s["ensemble"] == "pressure" else None)
    s["n_free_self_stresses"] = Z.shape[1]
    assert dense.min_norm_residual(Z, s["forces"]) <= 1e-9, "forces are not the least-norm ones"
    # power balance: Σ|V_na|² = −⟨f|γ + κr⟩ up to ⟨f|w⟩
    power = float(u @ u)
    work = -float(f @ (gamma + s["kappa"] * r))
    assert abs(power - work) <= 1e-10 * float(f @ terms) + 1e-300
    try:
        st = dense.solve_state(R, a, L, off, kappa=s["kappa"])
    except dense.LCPError:
        s["dense_solved"] = False
    else:
        s["dense_solved"] = True
        # velocities scale with the affine rates |γ| (V_na vanishes at round-off when no
        # contact is loaded)
        vscale = max(np.abs(st["V_na"]).max(initial=0.0), np.abs(gamma).max(initial=0.0), 1e-300)
        # two solutions whose contact velocities w err by δw differ in u by up to
        # |δw| / σ_min(S) = |δw| / √λ_min(N) along the active contacts: near a state of
        # self-stress (λ_min ~ 1e-11 was met: 3D N = 40, p = 653) the residuals at round-off
        # already move u by more than vtol, while both solve the model
        def residual(pairs_: np.ndarray, f_: np.ndarray, v: np.ndarray) -> float:
            act = pairs_[f_ > 0]
            if not len(act):
                return 0.0
            Sa, _, ra, ga = dense.build_S(R, a, L, off, act)
            return float(np.linalg.norm(Sa @ v.ravel() + ga + s["kappa"] * ra))
        slack = 0.0
        if len(c):
            # the smallest non-zero eigenvalue: N's null space (states of self-stress) moves
            # no velocity
            ev = np.linalg.eigvalsh(Sc @ Sc.T)
            lam = float(ev[ev > 1e-13 * ev[-1]][0])
            dw = residual(c, s["forces"], s["nonaffine"]) + residual(np.asarray(st["pairs"]).reshape(-1, 2), st["f"], st["V_na"])
            slack = dw / math.sqrt(lam)
        np.testing.assert_allclose(s["nonaffine"], st["V_na"], rtol=0, atol=vtol * vscale + slack)
    return s


def collisions(sim: asm_rs.Simulation) -> list[dict]:
    return [e for e in sim.events().to_pylist() if e["kind"] == "collision"]


def assert_events_finite(sim: asm_rs.Simulation) -> int:
    """Every collision approaches (v_coll < 0); a regular response has f_coll > 0, Ω_v > 0,
    Ω_c ≥ 1; a singular one has none (null), and the counter counts exactly these."""
    ev = collisions(sim)
    n_singular = 0
    for e in ev:
        assert e["v_coll"] < 0 and math.isfinite(e["v_coll"])
        if e["singular"]:
            n_singular += 1
            assert e["f_coll"] is None and e["omega_v"] is None and e["omega_c"] is None
        else:
            assert e["omega_v"] > 0 and math.isfinite(e["omega_v"])
            assert e["f_coll"] == pytest.approx(-e["omega_v"] * e["v_coll"], rel=1e-12)
            assert e["omega_c"] >= 1.0 - 1e-12
    return n_singular
