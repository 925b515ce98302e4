"""Constant-pressure and constant-volume ensembles."""

import numpy as np
import pytest

import asm_rs
import dense

N_SAMPLES = 10
RUN_STRAIN = 0.01


def kappa_from_active_set(s):
    """κ = −(p* DΩ + ⟨r|N⁻¹|γ⟩)/⟨r|N⁻¹|r⟩ on the contacts with f > 0 (DESIGN §1).

    Returns (κ, scale) or None when the active N is singular.
    """
    D = s["dim"]
    active = s["forces"] > 0.0
    S, _, r, gamma = dense.build_S(s["positions"], s["radii"], s["box_length"], s["offset"],
                                   s["contacts"][active])
    if not dense.forces_unique(S, np.ones(len(r))):
        return None
    N = S @ S.T
    Ninv_r = np.linalg.solve(N, r)
    omega = s["box_length"] ** D
    rNg = Ninv_r @ gamma
    rNr = Ninv_r @ r
    kappa = -(s["target_pressure"] * D * omega + rNg) / rNr
    return kappa, abs(s["target_pressure"] * D * omega / rNr) + abs(rNg / rNr)


@pytest.mark.parametrize("dim, n", [(2, 256), (3, 128)])
@pytest.mark.parametrize("p_target", [10.0, 100.0])
def test_constant_pressure_holds_at_every_sample(dim, n, p_target):
    sim = asm_rs.Simulation.prepare(dim=dim, n=n, pressure=p_target, seed=21, equilibration_strain=0.2)
    assert sim.ensemble == "pressure"
    assert sim.target_pressure == p_target
    s0 = dense.snapshot(sim)
    lengths = []
    for m in range(N_SAMPLES + 1):
        if m:
            sim.run(RUN_STRAIN)
        s = dense.snapshot(sim)
        assert abs(s["pressure"] - p_target) / p_target <= 1e-8, f"strain {s['strain']}"
        res = kappa_from_active_set(s)
        if res is not None:
            kappa, scale = res
            assert abs(s["kappa"] - kappa) <= 1e-8 * scale
        # The Lees–Edwards offset dilates with the box: δx/L advances by Δγ.
        frac = s["offset"] / s["box_length"] - s0["offset"] / s0["box_length"] - (s["strain"] - s0["strain"])
        assert abs(frac - np.round(frac)) < 1e-10
        assert s["packing_fraction"] == pytest.approx(
            dense.packing_fraction(s["radii"], s["box_length"], dim), rel=1e-12
        )
        lengths.append(s["box_length"])
    # The box breathes: κ is not identically 0 in flow.
    assert np.ptp(lengths) > 0


@pytest.mark.parametrize("dim, n, phi", [(2, 64, 0.80), (3, 128, 0.58)])
def test_constant_volume_keeps_packing_fraction(dim, n, phi):
    sim = asm_rs.Simulation.prepare(dim=dim, n=n, phi=phi, seed=22, equilibration_strain=0.2)
    assert sim.ensemble == "volume"
    assert sim.target_pressure is None
    assert sim.packing_fraction == pytest.approx(phi, rel=1e-10)
    L0 = sim.box_length
    phi0 = sim.packing_fraction
    off0, strain0 = sim.lees_edwards_offset, sim.strain
    pressures = []
    for m in range(N_SAMPLES + 1):
        if m:
            sim.run(RUN_STRAIN)
        assert sim.dilation_rate == 0.0
        assert sim.box_length == L0
        assert abs(sim.packing_fraction - phi0) <= 1e-12 * phi0
        # Offset advances by L per unit strain (mod L).
        diff = sim.lees_edwards_offset - off0 - (sim.strain - strain0) * L0
        assert abs(diff - L0 * np.round(diff / L0)) < 1e-10 * L0
        pressures.append(sim.pressure)
    assert min(pressures) > 0
    assert np.ptp(pressures) > 0  # pressure is free to fluctuate here


def test_volume_offset_advances_by_L_per_strain():
    L = 10.0
    R = np.array([[2.0, 2.0], [7.0, 7.0]])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), L, lees_edwards_offset=3.7)
    for _ in range(5):
        sim.run(0.3)
        expected = 3.7 + sim.strain * L
        diff = sim.lees_edwards_offset - expected
        assert abs(diff - L * np.round(diff / L)) < 1e-10 * L
        assert abs(sim.lees_edwards_offset) <= L


def test_from_state_pressure_ensemble_metadata():
    R = np.array([[2.0, 2.0], [7.0, 7.0]])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), 10.0, ensemble="pressure", pressure=5.0)
    assert sim.ensemble == "pressure"
    assert sim.target_pressure == 5.0
    vol = asm_rs.Simulation.from_state(R, np.full(2, 0.5), 10.0)
    assert vol.ensemble == "volume"
    assert vol.target_pressure is None
    assert vol.dilation_rate == 0.0


def test_dilute_pressure_ensemble_compresses_at_capped_rate():
    # No contacts: nothing resists, so κ sits at the cap −max_compression_rate
    # and the box shrinks as L0 exp(−rate γ).
    L0, rate = 10.0, 0.1
    R = np.array([[2.0, 2.0], [7.0, 7.0]])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), L0, ensemble="pressure", pressure=5.0,
                                       max_compression_rate=rate)
    assert sim.dilation_rate == pytest.approx(-rate, rel=1e-12)
    sim.run(0.5)
    assert len(sim.contacts) == 0
    assert sim.dilation_rate == pytest.approx(-rate, rel=1e-12)
    assert sim.box_length == pytest.approx(L0 * np.exp(-rate * 0.5), rel=1e-6)
    # Positions dilate about the origin with the box: fractional y is fixed.
    np.testing.assert_allclose(sim.positions[:, 1] / sim.box_length, R[:, 1] / L0, rtol=1e-6)


@pytest.mark.parametrize("p_target", [0.5e-3, 2e-3])
def test_pressure_ensemble_single_contact_analytic(p_target):
    # One contact (r = 1, θ = 3π/4, γ_c = −1/2) in a box of side 10:
    # p* = r f/(DΩ) fixes f = p* DΩ / r, and f = −(γ + κ r)/2 fixes κ.
    L, D = 10.0, 2
    u = np.array([np.cos(3 * np.pi / 4), np.sin(3 * np.pi / 4)])
    R = np.array([[5.0, 5.0] - u / 2, [5.0, 5.0] + u / 2])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), L, ensemble="pressure", pressure=p_target,
                                       max_compression_rate=1.0)
    f_exp = p_target * D * L**D
    kappa_exp = -(2 * f_exp - 0.5)
    assert sim.forces == pytest.approx([f_exp], rel=1e-10)
    assert sim.dilation_rate == pytest.approx(kappa_exp, rel=1e-10)
    assert sim.pressure == pytest.approx(p_target, rel=1e-10)
    for _ in range(3):
        sim.run(0.02)
        s = dense.snapshot(sim)
        assert abs(s["pressure"] - p_target) <= 1e-8 * p_target
        kappa, scale = kappa_from_active_set(s)
        assert abs(s["kappa"] - kappa) <= 1e-8 * scale
        np.testing.assert_allclose(
            s["velocities"], dense.affine_velocity(s["positions"], s["kappa"]) + s["nonaffine"], atol=1e-12
        )


@pytest.mark.parametrize("dim, n", [(2, 128), (3, 64)])
def test_near_jamming_start_is_an_exact_state_at_the_target(dim, n):
    """``start="near_jamming"``: at p* from the first state, and every sampled state exact
    against the dense reference while it is sheared. The seeds are ones whose start is
    kept (it is not the compression's state)."""
    from checks import assert_physical

    kw = dict(dim=dim, n=n, pressure=100.0, seed=3, equilibration_strain=0.0)
    sim = asm_rs.Simulation.prepare(start="near_jamming", **kw)
    compressed = asm_rs.Simulation.prepare(**kw)
    assert sim.packing_fraction != compressed.packing_fraction
    for _ in range(3):
        s = assert_physical(sim)
        assert abs(s["pressure"] - 100.0) <= 1e-8 * 100.0
        sim.run(0.005)
    assert len(sim.events()) > 0
