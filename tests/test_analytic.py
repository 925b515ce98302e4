"""Analytic cases (DESIGN.md §3): a rotating touching pair, a free pair that
collides, and the centre of mass of an isolated cluster.

Two touching particles with d = σ(cosθ, sinθ) (σ = a_i + a_k) in the flow
y x̂: the relative affine velocity (σ sinθ, 0) has radial part σ cosθ sinθ = γ_c
and tangential part −σ sin²θ, so while in compression (θ ∈ (π/2, π))

    f = −σ cosθ sinθ / 2,   dθ/dγ = −sin²θ  ⇔  cot θ(γ) = cot θ0 + γ,

and the contact opens when cot θ = 0, at γ_open = −cot θ0.
"""

import numpy as np
import pytest

import asm_rs
import dense

L = 10.0
ORIENT_TOL = 1e-8
FORCE_RTOL = 1e-8
EVENT_TOL = 1e-8
# Heun's global error is O(max_step²): closed-form comparisons at 1e-8 need a small step.
FINE = {"max_step": 1e-4}


def force_tol(f_exp, sigma):
    """1e-8 relative, floored at 1e-8 of the largest pair force σ/4.

    Near the opening f ≈ −σ cot θ / 2 → 0, and an orientation error δ (held to
    ORIENT_TOL) moves f by ≈ σδ/2: a pure relative criterion there would ask
    for an orientation 1/|cot θ| times better than ORIENT_TOL.
    """
    return FORCE_RTOL * max(abs(f_exp), sigma / 4)


def direction(theta, dim=2):
    u = np.zeros(dim)
    u[0], u[1] = np.cos(theta), np.sin(theta)
    return u


def expected_direction(cot, dim):
    """Unit vector with angle θ ∈ (0, π), cot θ = cot."""
    u = np.zeros(dim)
    u[0], u[1] = cot, 1.0
    return u / np.linalg.norm(u)


def pair_state(sim, i=0, k=1):
    """(d, n, force on pair {i,k} or 0) from the engine's current state."""
    R = sim.positions
    d = dense.min_image(R[k] - R[i], sim.box_length, sim.lees_edwards_offset)
    f = 0.0
    for (a, b), fc in zip(sim.contacts, sim.forces):
        if {int(a), int(b)} == {i, k}:
            f = float(fc)
    return d, d / np.linalg.norm(d), f


def check_pair_velocities(sim, f, n, i=0, k=1):
    """V = V^f(R) ± f n for an isolated pair: −f n on i, +f n on k."""
    V = sim.velocities
    Vf = dense.affine_velocity(sim.positions)
    np.testing.assert_allclose(V[i], Vf[i] - f * n, atol=1e-10 * L)
    np.testing.assert_allclose(V[k], Vf[k] + f * n, atol=1e-10 * L)
    np.testing.assert_allclose(sim.nonaffine_velocities, [-f * n, f * n], atol=1e-10)


def rows(sim, kind=None):
    out = sim.events().to_pylist()
    return [e for e in out if kind is None or e["kind"] == kind]


# --------------------------------------------------------------------------
# a. a touching pair rotating in shear
# --------------------------------------------------------------------------


def rotating_pair(theta0, dim, radii=(0.5, 0.5), accuracy=FINE):
    a = np.array(radii, dtype=np.float64)
    c = np.full(dim, L / 2)
    d = a.sum() * direction(theta0, dim)
    R = np.array([c - d / 2, c + d / 2])
    return asm_rs.Simulation.from_state(R, a, L, accuracy=accuracy), a.sum()


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize(
    "theta0, radii",
    [(3 * np.pi / 4, (0.5, 0.5)), (2.6, (0.5, 0.5)), (2.2, (0.5, 0.7))],
)
def test_touching_pair_rotates_as_cot_theta0_plus_strain(dim, theta0, radii):
    sim, sigma = rotating_pair(theta0, dim, radii)
    cot0 = 1.0 / np.tan(theta0)
    gamma_open = -cot0
    assert sim.strain == 0.0
    assert len(sim.contacts) == 1
    assert {int(x) for x in sim.contacts[0]} == {0, 1}
    x_cm0, y_cm = dense.cluster_centre(sim.positions, L, 0.0)[:2]
    z0 = sim.positions[:, 2].copy() if dim == 3 else None

    step = 0.05
    nsamples = 0
    while sim.strain + step < gamma_open - 0.02:
        if nsamples:
            sim.run(step)
        g = sim.strain
        cot = cot0 + g
        n_exp = expected_direction(cot, dim)
        f_exp = -sigma * n_exp[0] * n_exp[1] / 2
        d, n, f = pair_state(sim)
        assert np.linalg.norm(d) == pytest.approx(sigma, rel=1e-9)
        np.testing.assert_allclose(n, n_exp, atol=ORIENT_TOL, err_msg=f"strain {g}")
        assert f == pytest.approx(f_exp, abs=force_tol(f_exp, sigma)), f"strain {g}"
        check_pair_velocities(sim, f, n)
        # Relative velocity is purely tangential: σ (sin³θ, −sin²θ cosθ).
        V = sim.velocities
        s, c = n_exp[1], n_exp[0]
        rel_exp = sigma * np.array([s**3, -(s**2) * c] + [0.0] * (dim - 2))
        # |d rel_exp/dθ| ≤ 1.2 σ, and θ is held to ORIENT_TOL.
        np.testing.assert_allclose(V[1] - V[0], rel_exp, atol=2 * ORIENT_TOL * sigma)
        # Centre of mass: y fixed, x advected by y_cm (forces cancel).
        R = sim.positions
        cm = dense.cluster_centre(R, L, sim.lees_edwards_offset)
        assert cm[1] == pytest.approx(y_cm, abs=1e-10)
        dx = dense.min_image(np.array([[cm[0] - x_cm0 - y_cm * g, 0.0]]), L, 0.0)
        assert abs(dx[0, 0]) < 1e-9
        if dim == 3:
            np.testing.assert_allclose(R[:, 2], z0, atol=1e-12)
        nsamples += 1
    assert nsamples >= 5
    assert rows(sim) == [], "no event happens before the opening"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("theta0", [3 * np.pi / 4, 2.6])
def test_touching_pair_opens_at_minus_cot_theta0(dim, theta0):
    sim, sigma = rotating_pair(theta0, dim)
    gamma_open = -1.0 / np.tan(theta0)
    sim.run(gamma_open + 0.2)
    assert sim.strain == pytest.approx(gamma_open + 0.2, abs=1e-12)
    ev = rows(sim)
    assert [e["kind"] for e in ev] == ["opening"]
    e = ev[0]
    assert {e["i"], e["k"]} == {0, 1}
    assert e["strain"] == pytest.approx(gamma_open, abs=EVENT_TOL)
    for col in ("v_coll", "f_coll", "omega_v", "omega_c"):
        assert e[col] is None, col
    # After the opening the pair moves affinely and separates.
    f = sim.forces
    assert np.all(f == 0.0) or len(f) == 0
    np.testing.assert_allclose(sim.nonaffine_velocities, 0.0, atol=1e-12)
    np.testing.assert_allclose(sim.velocities, dense.affine_velocity(sim.positions), atol=1e-12 * L)
    d, _, _ = pair_state(sim)
    # Free relative motion after opening: d = σ(0.2, 1) at strain γ_open + 0.2.
    np.testing.assert_allclose(d, sigma * np.array([0.2, 1.0] + [0.0] * (dim - 2)), atol=1e-7)


# --------------------------------------------------------------------------
# b. a free pair that collides
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("radii", [(0.5, 0.5), (0.5, 0.7)])
def test_free_pair_collision_and_opening(dim, radii):
    a = np.array(radii)
    sigma = a.sum()
    dx0, dy = -1.5, 0.8
    c = np.full(dim, L / 2)
    d0 = np.zeros(dim)
    d0[0], d0[1] = dx0, dy
    R = np.array([c - d0 / 2, c + d0 / 2])
    sim = asm_rs.Simulation.from_state(R, a, L, accuracy=FINE)
    assert len(sim.contacts) == 0 or np.all(sim.forces == 0)

    # (dx0 + dy γ)² + dy² = σ², earliest root, approaching (dx < 0).
    h = np.sqrt(sigma**2 - dy**2)
    gamma_c = (-h - dx0) / dy
    n_c = np.array([-h, dy]) / sigma
    v_coll = n_c[0] * dy  # n · (relative affine velocity (dy, 0)) < 0
    f_coll = -v_coll / 2  # Ω_v = ⟨α|N⁻¹|α⟩ = 1/2
    cot_c = n_c[0] / n_c[1]
    gamma_open = gamma_c - cot_c
    assert v_coll < 0 and 0 < gamma_c < gamma_open

    # Before the collision the pair moves affinely.
    sim.run(gamma_c - 0.05)
    assert rows(sim) == []
    d, _, f = pair_state(sim)
    assert f == 0.0
    np.testing.assert_allclose(d[:2], [dx0 + dy * sim.strain, dy], atol=1e-12 * L)
    np.testing.assert_allclose(sim.nonaffine_velocities, 0.0, atol=1e-14)

    # In contact: f = −σ cosθ sinθ/2, cot θ = cot θ_c + (γ − γ_c).
    sim.run(0.05 + 0.5 * (gamma_open - gamma_c))
    ev = rows(sim)
    assert [e["kind"] for e in ev] == ["collision"]
    e = ev[0]
    assert {e["i"], e["k"]} == {0, 1}
    assert e["strain"] == pytest.approx(gamma_c, abs=EVENT_TOL)
    assert e["v_coll"] == pytest.approx(v_coll, rel=1e-8)
    assert e["f_coll"] == pytest.approx(f_coll, rel=1e-8)
    assert e["omega_v"] == pytest.approx(0.5, rel=1e-8)
    assert e["omega_c"] == pytest.approx(1.0, rel=1e-8)
    assert e["n_opened"] == 0
    cot = cot_c + (sim.strain - gamma_c)
    n_exp = expected_direction(cot, dim)
    d, n, f = pair_state(sim)
    np.testing.assert_allclose(n, n_exp, atol=ORIENT_TOL)
    f_exp = -sigma * n_exp[0] * n_exp[1] / 2
    assert f == pytest.approx(f_exp, abs=force_tol(f_exp, sigma))
    check_pair_velocities(sim, f, n)

    # And it opens when cot θ reaches 0.
    sim.run(gamma_open + 0.1 - sim.strain)
    ev = rows(sim)
    assert [e["kind"] for e in ev] == ["collision", "opening"]
    assert {ev[1]["i"], ev[1]["k"]} == {0, 1}
    assert ev[1]["strain"] == pytest.approx(gamma_open, abs=EVENT_TOL)
    np.testing.assert_allclose(sim.nonaffine_velocities, 0.0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("theta0", [3 * np.pi / 4, 2.4])
def test_default_preset_holds_the_rotating_pair_to_1e_6(dim, theta0):
    """The step's error control alone (no hand-set max_step) keeps the orientation, the
    force and the opening strain within 1e-6 of the closed form (Heun at max_step 0.05,
    without error control, was off by 1e-4)."""
    sim, sigma = rotating_pair(theta0, dim, accuracy=None)
    cot0 = 1.0 / np.tan(theta0)
    gamma_open = -cot0
    while sim.strain + 0.05 < gamma_open - 0.02:
        sim.run(0.05)
        n_exp = expected_direction(cot0 + sim.strain, dim)
        _, n, f = pair_state(sim)
        np.testing.assert_allclose(n, n_exp, atol=1e-6, err_msg=f"strain {sim.strain}")
        assert f == pytest.approx(-sigma * n_exp[0] * n_exp[1] / 2, abs=1e-6 * sigma)
    sim.run(gamma_open + 0.1 - sim.strain)
    ev = rows(sim)
    assert [e["kind"] for e in ev] == ["opening"]
    assert ev[0]["strain"] == pytest.approx(gamma_open, abs=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_default_preset_holds_the_free_pair_to_1e_6(dim):
    """Collision and opening strains of a free pair, at the default preset."""
    dx0, dy = -1.5, 0.8
    c = np.full(dim, L / 2)
    d0 = np.zeros(dim)
    d0[0], d0[1] = dx0, dy
    sim = asm_rs.Simulation.from_state(np.array([c - d0 / 2, c + d0 / 2]), np.full(2, 0.5), L)
    h = np.sqrt(1.0 - dy**2)
    gamma_c = (-h - dx0) / dy
    gamma_open = gamma_c + h / dy
    sim.run(gamma_open + 0.1)
    ev = rows(sim)
    assert [e["kind"] for e in ev] == ["collision", "opening"]
    assert ev[0]["strain"] == pytest.approx(gamma_c, abs=1e-9)
    assert ev[1]["strain"] == pytest.approx(gamma_open, abs=1e-6)


def test_pair_moving_apart_never_collides():
    # Same geometry mirrored (k to the right of i and above): separating.
    R = np.array([[5.0, 4.6], [6.5, 5.4]])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), L, accuracy=FINE)
    sim.run(3.0)
    assert rows(sim) == []
    d, _, _ = pair_state(sim)
    np.testing.assert_allclose(d, [1.5 + 0.8 * 3.0, 0.8], atol=1e-9)
    np.testing.assert_allclose(sim.nonaffine_velocities, 0.0, atol=1e-14)


# --------------------------------------------------------------------------
# c. centre of mass of an isolated cluster
# --------------------------------------------------------------------------


def compressed_cluster(dim, n=4):
    """A deterministic tree cluster with at least two loaded contacts."""
    for seed in range(200):
        rng = np.random.default_rng(seed)
        R, a, _ = dense.random_tree_cluster(rng, n, dim, centre=np.full(dim, L / 2))
        st = dense.solve_state(R, a, L, 0.0)
        if np.sum(st["f"] > 0.05) >= 2:
            return R, a, st
    raise RuntimeError("no suitable cluster")


@pytest.mark.parametrize("dim", [2, 3])
def test_isolated_cluster_centre_of_mass_follows_affine_flow(dim):
    R0, a, st = compressed_cluster(dim)
    sim = asm_rs.Simulation.from_state(R0, a, L, accuracy=FINE)
    keys, fe, fd = dense.aligned_forces(sim.contacts, sim.forces, st["pairs"], st["f"])
    np.testing.assert_allclose(fe, fd, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(sim.nonaffine_velocities)) > 0.05  # not trivially affine

    def centre(R):
        return dense.cluster_centre(R, L, sim.lees_edwards_offset)

    cm0 = centre(sim.positions)
    for _ in range(10):
        sim.run(0.1)
        R, V = sim.positions, sim.velocities
        cm = centre(R)
        # V_cm = V^f(R_cm) = (y_cm, 0, 0): contact forces cancel in pairs.
        v_exp = np.zeros(dim)
        v_exp[0] = cm[1]  # the cluster sits mid-box: no particle wraps in y
        np.testing.assert_allclose(V.mean(axis=0), v_exp, atol=1e-10 * L)
        expected = cm0.copy()
        expected[0] += cm0[1] * sim.strain
        np.testing.assert_allclose(dense.min_image(cm - expected, L, 0.0), 0.0, atol=1e-9)
