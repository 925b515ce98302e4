"""Invariants along longer runs at N = 256: physical forces, no overlaps,
finite state, a sane event log.

Strain budgets are set by the engine's speed on a 2-core machine (3D at
p = 1000 is dominated by prepare()); the slow ones carry the ``slow`` marker.
"""

import os

import numpy as np
import pytest

import asm_rs
import dense

N = 256

# (dim, p*, strain, sampling step, equilibration strain). At p = 1000 a unit of strain holds
# ~1e5 collisions (3D, N = 256), which this engine resolves at ~80/s on one core, so the
# p = 1000 runs are short: about 2.5k (3D) and 10k (2D) collisions after the preparation.
# ASM_RS_LONG_RUNS=1 runs every case for 3 strain units instead (hours in 3D at p = 1000).
LONG = os.environ.get("ASM_RS_LONG_RUNS") == "1"
RUNS = [
    pytest.param(2, 10.0, 2.0, 0.1, 0.2, id="2d-p10"),
    pytest.param(3, 10.0, 0.5, 0.1, 0.2, id="3d-p10", marks=pytest.mark.slow),
    pytest.param(2, 1000.0, 0.3, 0.05, 0.05, id="2d-p1000", marks=pytest.mark.slow),
    pytest.param(3, 1000.0, 0.04, 0.01, 0.01, id="3d-p1000", marks=pytest.mark.slow),
]
if LONG:
    RUNS = [pytest.param(*p.values[:2], 3.0, 0.1, 0.2, id=p.id, marks=p.marks) for p in RUNS]


def check_state(s):
    where = f"strain {s['strain']}"
    for key in ("positions", "radii", "velocities", "nonaffine", "forces"):
        assert np.all(np.isfinite(s[key])), f"{key} not finite at {where}"
    for key in ("pressure", "shear_stress", "box_length", "offset", "kappa", "packing_fraction"):
        assert np.isfinite(s[key]), f"{key} not finite at {where}"
    assert np.all(s["forces"] >= 0.0), f"negative force {s['forces'].min()} at {where}"
    geom = (s["positions"], s["radii"], s["box_length"], s["offset"])
    worst = dense.min_relative_gap(*geom)
    assert worst >= -1e-9, f"overlap of {-worst:.2e} diameters at {where}"
    _, gaps, sig = dense.pair_gaps(*geom, s["contacts"])
    assert len(gaps) > 0, f"no contacts at {where}"
    assert np.max(np.abs(gaps) / sig) <= 1e-8, f"a contact is not touching at {where}"
    p_target = s["target_pressure"]
    assert abs(s["pressure"] - p_target) <= 1e-8 * p_target, where
    assert np.all((s["positions"] >= 0) & (s["positions"] < s["box_length"]))


def check_events(ev, n, strain0, strain1):
    assert ev, "no events at all"
    strains = np.array([e["strain"] for e in ev])
    assert np.all(np.isfinite(strains))
    assert np.all(np.diff(strains) >= 0), "events out of order"
    assert strains[0] >= strain0 - 1e-12 and strains[-1] <= strain1 + 1e-12
    for e in ev:
        assert e["kind"] in ("collision", "opening")
        assert 0 <= e["i"] < n and 0 <= e["k"] < n and e["i"] != e["k"]
        if e["kind"] == "collision" and e["singular"]:
            # it closes a state of self-stress: no linear response exists
            assert e["v_coll"] < 0 and all(e[c] is None for c in ("f_coll", "omega_v", "omega_c")), e
        elif e["kind"] == "collision":
            vals = [e[c] for c in ("v_coll", "f_coll", "omega_v", "omega_c")]
            assert all(v is not None and np.isfinite(v) for v in vals), e
            assert e["v_coll"] < 0, e
            assert e["f_coll"] > 0, e
            # Ω_v = (N_a⁻¹)_αα ≥ 1/N_αα = 1/2;  Ω_c = |Δf|²/Δf_α² ≥ 1.
            assert e["omega_v"] >= 0.5 * (1 - 1e-9), e
            assert e["omega_c"] >= 1 - 1e-9, e
            assert e["f_coll"] == pytest.approx(-e["omega_v"] * e["v_coll"], rel=1e-8)
            assert e["n_opened"] is not None and e["n_opened"] >= 0


@pytest.mark.parametrize("dim, p_target, strain, step, equilibration", RUNS)
def test_run_invariants(dim, p_target, strain, step, equilibration):
    sim = asm_rs.Simulation.prepare(dim=dim, n=N, pressure=p_target, seed=31, equilibration_strain=equilibration)
    n_before = sim.events().num_rows
    strain0 = sim.strain
    assert sim.target_pressure == p_target
    check_state(dense.snapshot(sim))
    for _ in range(int(round(strain / step))):
        sim.run(step)
        check_state(dense.snapshot(sim))
    assert sim.strain == pytest.approx(strain0 + strain, abs=1e-9)
    ev = sim.events().to_pylist()[n_before:]
    check_events(ev, N, strain0, sim.strain)
    n_coll = sum(e["kind"] == "collision" for e in ev)
    n_open = sum(e["kind"] == "opening" for e in ev)
    assert n_coll > 0
    # Stationary coordination: contacts open about as often as they form
    # (collisions form one each; n_opened counts those a collision opens).
    n_open_total = n_open + sum(e["n_opened"] for e in ev if e["kind"] == "collision")
    assert n_open_total > 0
