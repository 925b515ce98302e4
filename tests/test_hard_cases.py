"""Hard cases: each test asserts the physics of a state the engine finds hard, against the
dense reference (tests/dense.py) or a closed form, not just that nothing crashed. Every
sampled state also passes :func:`checks.assert_physical`.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg

import asm_rs
import dense
from checks import assert_events_finite, assert_physical, collisions

# --------------------------------------------------------------------------
# near jamming
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dim, phi_max", [(2, 0.86), (3, 0.66)])
def test_near_jamming_p_1e4_and_1e5(dim, phi_max):
    """At p = 1e4 and 1e5 the packing sits at jamming to 1/p: N's condition number (over its
    nonzero eigenvalues) is 3e3 – 3e8 at N = 64, and the network is so close to isostatic
    that collisions often close a state of self-stress (30–40 % of them in these runs, none
    at p = 100). Every sampled state still solves the model exactly."""
    phis = []
    for p in (1e4, 1e5):
        sim = asm_rs.Simulation.prepare(dim=dim, n=64, pressure=p, seed=3, equilibration_strain=0.01)
        for _ in range(3):
            sim.run(3e-3)
            s = assert_physical(sim)
            S = s["constraint_matrix"].toarray()
            ev = np.linalg.eigvalsh(S @ S.T)
            assert ev.max() / ev[ev > 1e-10].min() > 1e3
        assert len(collisions(sim)) > 30
        assert assert_events_finite(sim) > 0
        phis.append(s["packing_fraction"])
        assert s["packing_fraction"] < phi_max
    # at jamming φ moves by O(1/p) between the two pressures
    assert abs(phis[1] - phis[0]) < 1e-3


# --------------------------------------------------------------------------
# singular N: states of self-stress
# --------------------------------------------------------------------------


def hex_patch(L: float) -> tuple[np.ndarray, np.ndarray]:
    """Seven touching unit disks, a centre and its six neighbours: 12 contacts on 14 − 3
    degrees of freedom, one state of self-stress."""
    t = np.arange(6) * np.pi / 3 + 0.1
    R = np.vstack([[0.0, 0.0], np.c_[np.cos(t), np.sin(t)]])
    return R + L / 2, np.full(7, 0.5)


def cuboctahedron(L: float) -> tuple[np.ndarray, np.ndarray]:
    """Thirteen touching unit spheres, a centre and its 12 FCC neighbours: 36 contacts on
    39 − 6 degrees of freedom."""
    shell = []
    for i, j in itertools.combinations(range(3), 2):
        for si, sj in itertools.product((1.0, -1.0), repeat=2):
            v = np.zeros(3)
            v[i], v[j] = si, sj
            shell.append(v / np.sqrt(2))
    return np.vstack([np.zeros(3), shell]) + L / 2, np.full(13, 0.5)


@pytest.mark.parametrize("build, n_contacts, n_self_stress", [(hex_patch, 12, 1), (cuboctahedron, 36, 4)])
def test_over_constrained_cluster_under_compression(build, n_contacts, n_self_stress):
    """A compressed crystalline cluster loads every contact: N is singular. Velocities are
    the unique QP solution; the stresses are unique too (a self-stress that does not wrap the
    box carries none); the forces are the minimum-norm ones: the dense reference's with
    their part along the self-stresses projected out."""
    L = 20.0
    R, a = build(L)
    rate = 2.0  # above the largest shear rate of any contact: every contact is compressed
    sim = asm_rs.Simulation.from_state(R, a, L, ensemble="pressure", pressure=1e6, max_compression_rate=rate)
    for step in range(5):
        if step:
            sim.run(0.1)
        s = assert_physical(sim, max_rate=rate)
        assert len(s["contacts"]) == n_contacts and np.all(s["forces"] > 0)
        S = s["constraint_matrix"].toarray()
        # the self-stresses: singular values of S at the accuracy of the geometry (gaps held
        # to projection_tol = 1e-13), every other one O(1)
        sv = scipy.linalg.svdvals(S)
        assert np.sum(sv < 1e-11 * sv[0]) == n_self_stress and sv[-n_self_stress - 1] > 1e-3 * sv[0]
        st = dense.solve_state(s["positions"], a, s["box_length"], s["offset"], kappa=s["kappa"])
        assert s["pressure"] == pytest.approx(st["pressure"], rel=1e-12)
        assert s["shear_stress"] == pytest.approx(st["shear_stress"], rel=1e-12)
        keys, fe, fd = dense.aligned_forces(s["contacts"], s["forces"], st["pairs"], st["f"])
        Sk, *_ = dense.build_S(s["positions"], a, s["box_length"], s["offset"], np.array(keys))
        Z = scipy.linalg.null_space(Sk.T, rcond=1e-11)
        f_min = fd - Z @ (Z.T @ fd)
        assert np.all(f_min > 0)
        np.testing.assert_allclose(fe, f_min, rtol=0, atol=1e-10 * np.abs(f_min).max())
    # compressed as a rigid body: the box shrinks, the cluster does not
    assert s["box_length"] < 0.75 * L
    assert sim.stats()["collisions"] == 0


def test_hexagonal_patch_sheared_at_constant_volume():
    """The patch in plain shear: the contacts along the extensional axis open, the rest
    rotate with the flow; every state on the way solves the model."""
    L = 20.0
    R, a = hex_patch(L)
    sim = asm_rs.Simulation.from_state(R, a, L)
    for _ in range(6):
        assert_physical(sim)
        sim.run(0.25)
    assert_events_finite(sim)
    assert any(e["kind"] == "opening" for e in sim.events().to_pylist())


def test_monodisperse_2d_crystallises_and_counts_singular_collisions():
    """Monodisperse disks order into hexagonal patches; collisions that close a state of
    self-stress have no linear response and are flagged and counted, not logged as garbage."""
    sim = asm_rs.Simulation.prepare(dim=2, n=64, pressure=100.0, sizes="monodisperse", seed=2,
                                    equilibration_strain=0.05)
    for _ in range(4):
        sim.run(0.02)
        assert_physical(sim)
    n_singular = assert_events_finite(sim)
    assert n_singular == sim.stats()["singular_responses"] > 0


# --------------------------------------------------------------------------
# simultaneous events
# --------------------------------------------------------------------------


def test_two_copies_of_a_pair_collide_at_the_same_strain():
    """Two identical free pairs, one shifted along x: the flow treats them alike, so both
    collide at the closed-form strain, one after the other at one strain."""
    L = 20.0
    sigma, dx0, dy = 1.0, -1.5, 0.8
    base = np.array([[5.0, 5.0], [5.0 + dx0, 5.0 + dy]])
    R = np.vstack([base, base + [10.0, 0.0]])
    sim = asm_rs.Simulation.from_state(R, np.full(4, 0.5), L)
    gamma_c = (np.sqrt(sigma**2 - dy**2) + dx0) / -dy
    sim.run(gamma_c + 0.05)
    ev = collisions(sim)
    assert len(ev) == 2 and {frozenset((e["i"], e["k"])) for e in ev} == {frozenset((0, 1)), frozenset((2, 3))}
    for e in ev:
        assert e["strain"] == pytest.approx(abs(gamma_c), abs=1e-8)
    assert ev[0]["v_coll"] == pytest.approx(ev[1]["v_coll"], rel=1e-9)
    s = assert_physical(sim)
    assert len(s["contacts"]) == 2
    assert s["forces"][0] == pytest.approx(s["forces"][1], rel=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_point_symmetric_three_body_collision(dim):
    """A particle at the flow's centre line hit from both sides by mirror images (simple
    shear is symmetric under R → −R): two collisions at one strain, coupled through the
    middle particle, and a symmetric result (equal forces, the middle particle at rest)."""
    L = 20.0
    c = np.full(dim, L / 2)
    d = np.zeros(dim)
    d[0], d[1] = -1.6, 0.7
    R = np.array([c, c + d, c - d])
    sim = asm_rs.Simulation.from_state(R, np.full(3, 0.5), L)
    sim.run(1.5)
    ev = collisions(sim)
    assert len(ev) == 2
    assert ev[0]["strain"] == pytest.approx(ev[1]["strain"], abs=1e-8)
    sim2 = asm_rs.Simulation.from_state(R, np.full(3, 0.5), L)
    sim2.run(ev[0]["strain"] + 0.01)
    s = assert_physical(sim2)
    assert len(s["contacts"]) == 2
    assert s["forces"][0] == pytest.approx(s["forces"][1], rel=1e-9)
    # the centre particle sits where the flow vanishes relative to it: it stays at rest
    # relative to the box's mid-plane (affine velocity there is L/2 x̂)
    v0 = s["velocities"][0]
    np.testing.assert_allclose(v0, np.eye(dim)[0] * (L / 2), atol=1e-9)


# --------------------------------------------------------------------------
# grazing collisions, and an opening exactly as another contact forms
# --------------------------------------------------------------------------


@pytest.mark.parametrize("eps", [1e-4, 1e-8, 1e-12])
def test_grazing_collision_matches_closed_form(eps):
    """A free pair whose impact parameter is σ(1 − ε): v_coll = −dy √(σ² − dy²)/σ → 0 like
    √ε. The collision is found at its closed-form strain, or, once v_coll is below the
    round-off of the velocities, the pair passes as a tangential touch; never an overlap."""
    L = 20.0
    sigma = 1.0
    dy = sigma * (1.0 - eps)
    dx0 = -2.0
    R = np.array([[5.0, 5.0], [5.0 + dx0, 5.0 + dy]])
    sim = asm_rs.Simulation.from_state(R, np.full(2, 0.5), L, accuracy={"max_step": 1e-3})
    h = np.sqrt(sigma**2 - dy**2)
    gamma_c = (-h - dx0) / dy
    v_exp = -dy * h / sigma
    # sample densely around the touch: no overlap at any sample
    sim.run(gamma_c - 0.01)
    for _ in range(20):
        sim.run(0.001)
        assert_physical(sim)
    ev = collisions(sim)
    if ev:
        assert len(ev) == 1
        assert ev[0]["strain"] == pytest.approx(gamma_c, abs=1e-6)
        assert ev[0]["v_coll"] == pytest.approx(v_exp, rel=1e-3, abs=1e-10)
        assert ev[0]["f_coll"] == pytest.approx(-v_exp / 2, rel=1e-3, abs=1e-10)
    else:
        assert abs(v_exp) < 1e-5


def test_contact_opens_exactly_as_another_forms():
    """Pair A touches and opens at γ = −cot θ0; pair B, far away, is placed to collide at
    that same strain. Both events land at the closed-form strain."""
    L = 20.0
    theta0 = 2.6
    gamma_open = -1.0 / np.tan(theta0)
    dy = 0.8
    dx0 = -np.sqrt(1.0 - dy**2) - dy * gamma_open  # B collides at γ = gamma_open
    pa = np.array([[5.0, 5.0], [5.0 + np.cos(theta0), 5.0 + np.sin(theta0)]])
    pb = np.array([[14.0, 14.0], [14.0 + dx0, 14.0 + dy]])
    # Heun's error is O(max_step²): the closed-form strains at 1e-8 need a small step
    sim = asm_rs.Simulation.from_state(np.vstack([pa, pb]), np.full(4, 0.5), L, accuracy={"max_step": 1e-4})
    assert_physical(sim)
    sim.run(gamma_open + 0.02)
    ev = sim.events().to_pylist()
    kinds = {(e["kind"], frozenset((e["i"], e["k"]))) for e in ev}
    assert ("opening", frozenset((0, 1))) in kinds and ("collision", frozenset((2, 3))) in kinds
    for e in ev:
        assert e["strain"] == pytest.approx(gamma_open, abs=1e-8)
    s = assert_physical(sim)
    assert [tuple(sorted(p)) for p in s["contacts"].tolist()] == [(2, 3)]


# --------------------------------------------------------------------------
# boundary-crossing contacts
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_packing_shifted_through_the_lees_edwards_boundary_collides_the_same(dim):
    """Lees–Edwards boundaries are invariant under translation, so a dense packing shifted
    by half the box in y (and a bit in x), which moves a share of its contacts across the
    sheared boundary and others off it, has the same collisions: the same pairs at the same
    strains, with the same v_coll, f_coll, Ω_v and Ω_c, and the same forces at the end."""
    sim = asm_rs.Simulation.prepare(dim=dim, n=64, pressure=30.0, seed=9, equilibration_strain=0.1)
    R, a, L, off = sim.positions, sim.radii, sim.box_length, sim.lees_edwards_offset
    shift = np.zeros(dim)
    shift[:2] = 0.31 * L, 0.5 * L

    def run(positions):
        s = asm_rs.Simulation.from_state(positions, a, L, lees_edwards_offset=off, ensemble="pressure",
                                         pressure=30.0, max_compression_rate=10.0)
        s.set_observe(response_every=1)
        s.reset_log()
        s.run(0.02)
        return s, collisions(s)

    def crossing(s):
        c = s.contacts
        return int(np.sum(np.abs(s.positions[c[:, 0], 1] - s.positions[c[:, 1], 1]) > L / 2))

    (A, ca), (B, cb) = run(R), run(dense.wrap_positions(R + shift, L, off))
    assert len(ca) > 10 and len(ca) == len(cb)
    assert crossing(A) > 0 and crossing(B) > 0 and crossing(A) != crossing(B)
    assert [{e["i"], e["k"]} for e in ca] == [{e["i"], e["k"]} for e in cb]
    # the two trajectories part at round-off, which the error control keeps near 1e-9 over
    # this strain: a boundary handled apart would differ at order one
    for col in ("strain", "v_coll", "f_coll", "omega_v", "omega_c"):
        a_, b_ = np.array([e[col] for e in ca]), np.array([e[col] for e in cb])
        np.testing.assert_allclose(b_, a_, rtol=1e-6, atol=1e-7 * np.abs(a_).max(), err_msg=col)
    _, fa, fb = dense.aligned_forces(A.contacts, A.forces, B.contacts, B.forces)
    np.testing.assert_allclose(fb, fa, rtol=1e-6, atol=1e-7 * np.abs(fa).max())
    assert_physical(B)


# --------------------------------------------------------------------------
# sizes, tiny and dilute systems, rattlers
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_extreme_polydispersity_ratio_10(dim):
    """Diameter ratio 10: the small particles rattle in the cages of the large ones. Rattlers
    (zero contacts) move with the flow exactly; the rest solves the model."""
    sim = asm_rs.Simulation.prepare(dim=dim, n=64, pressure=100.0, sizes="polydisperse", size_ratio=10.0,
                                    seed=4, equilibration_strain=0.05)
    a = sim.radii
    assert a.max() / a.min() > 5
    for _ in range(3):
        sim.run(0.01)
        s = assert_physical(sim)
        touched = np.zeros(sim.n, bool)
        touched[s["contacts"].ravel()] = True
        assert np.all(s["nonaffine"][~touched] == 0.0)
    assert_events_finite(sim)


@pytest.mark.parametrize("dim, n", [(2, 2), (2, 3), (3, 2), (3, 3), (2, 8)])
def test_tiny_systems_cannot_carry_pressure(dim, n):
    """Too few particles to jam in a box the neighbour search allows: a prompt
    UnreachableError that names box_length and what is allowed (before: minutes of ever
    smaller steps, or a NumericalError after a strain of 345)."""
    with pytest.raises(asm_rs.UnreachableError, match=r"box_length = .*allowed is box_length > "):
        asm_rs.Simulation.prepare(dim=dim, n=n, pressure=100.0, seed=1)


def test_tiny_system_stops_with_its_state_intact():
    """A pair at constant pressure compresses its box to the smallest allowed side and
    stops; the state is the last valid one and the simulation still answers."""
    sim = asm_rs.Simulation.from_state(np.array([[1.0, 1.0], [4.0, 3.0]]), np.full(2, 0.5), 8.0,
                                       ensemble="pressure", pressure=10.0, max_compression_rate=1.0)
    with pytest.raises(asm_rs.UnreachableError):
        sim.run(10.0)
    assert 0 < sim.strain < 10.0
    assert sim.box_length > 2 * (2 * 0.5 + 0.3)
    assert_physical(sim)
    assert sim.n_events == 0 or all(np.isfinite(e["strain"]) for e in sim.events().to_pylist())


@pytest.mark.parametrize("dim", [2, 3])
def test_dilute_start_without_contacts_moves_affinely(dim):
    """A dilute configuration with no contact: no forces, zero stresses, the particles move
    exactly with the flow until the first collision."""
    rng = np.random.default_rng(7)
    L, n = 30.0, 12
    while True:
        R = rng.uniform(0, L, size=(n, dim))
        if dense.min_relative_gap(R, np.full(n, 0.5), L, 0.0) > 0.5:
            break
    sim = asm_rs.Simulation.from_state(R, np.full(n, 0.5), L)
    s = assert_physical(sim)
    assert len(s["contacts"]) == 0 and s["pressure"] == 0.0 and s["shear_stress"] == 0.0
    np.testing.assert_array_equal(s["nonaffine"], 0.0)
    sim.run(2.0)
    assert_physical(sim)
    first = min((e["strain"] for e in collisions(sim)), default=np.inf)
    probe = asm_rs.Simulation.from_state(R, np.full(n, 0.5), L)
    probe.run(min(first, 2.0) * 0.99)
    drift = dense.min_image(probe.positions - R, L, probe.lees_edwards_offset)
    expected = np.zeros_like(R)
    expected[:, 0] = R[:, 1] * probe.strain
    np.testing.assert_allclose(drift, dense.min_image(expected, L, probe.lees_edwards_offset), atol=1e-9)


def test_free_particles_and_rattlers_in_a_packing():
    """In a jammed packing: particles without contacts have V_na = 0 exactly, and the
    engine's rattler count is the recursive removal of particles with < D + 1 contacts."""
    sim = asm_rs.Simulation.prepare(dim=2, n=128, pressure=10.0, seed=8, equilibration_strain=0.1)
    sim.run(0.02)
    s = assert_physical(sim)
    deg = np.bincount(s["contacts"].ravel(), minlength=sim.n)
    np.testing.assert_array_equal(s["nonaffine"][deg == 0], 0.0)
    # the recursive removal of DESIGN §6, densely
    alive = np.ones(sim.n, bool)
    while True:
        live = s["contacts"][alive[s["contacts"]].all(axis=1)]
        drop = alive & (np.bincount(live.ravel(), minlength=sim.n) < 3)
        if not drop.any():
            break
        alive &= ~drop
    np.testing.assert_array_equal(sim.rattlers(), ~alive)
    assert 0 < (~alive).sum() < sim.n and (deg == 0).sum() <= (~alive).sum()


# --------------------------------------------------------------------------
# long runs
# --------------------------------------------------------------------------


@pytest.mark.slow
def test_ten_strain_units_without_drift():
    """2D N = 64 at p = 100 for 10 strain units (the Lees–Edwards offset wraps ten times):
    contact distances stay at contact to 1e-12 and nothing overlaps, at every sample."""
    sim = asm_rs.Simulation.prepare(dim=2, n=64, pressure=100.0, seed=9, equilibration_strain=0.0)
    worst = 0.0
    for _ in range(20):
        sim.run(0.5)
        s = assert_physical(sim)
        _, gaps, sig = dense.pair_gaps(s["positions"], s["radii"], s["box_length"], s["offset"], s["contacts"])
        worst = max(worst, float(np.abs(gaps / sig).max(initial=0.0)))
    assert sim.strain == pytest.approx(10.0)
    assert worst < 1e-12
    assert sim.stats()["collisions"] > 100
