"""Lees–Edwards boundaries: a contact or collision through a face behaves as the
same pair inside the box (DESIGN.md §1: the image one box up in y sits at
x + δx and moves L faster in x)."""

import numpy as np
import pytest

import asm_rs
import dense

L = 10.0
OFFSET = 0.37 * L


def direction(theta, dim=2):
    u = np.zeros(dim)
    u[0], u[1] = np.cos(theta), np.sin(theta)
    return u


# Where the first particle of the straddling cluster sits (unwrapped): near
# the top face, the bottom face, the right x face, and a corner.
PLACEMENTS = {
    "top": [4.0, L - 0.2],
    "bottom": [4.0, -0.4],
    "x-face": [0.3, 5.0],
    "corner": [L - 0.2, L - 0.3],
}


def pair_sims(theta0, where, dim=2, radii=(0.5, 0.5)):
    """The same touching pair inside the box and placed through a face."""
    a = np.array(radii)
    d = a.sum() * direction(theta0, dim)
    inside = np.array([np.full(dim, L / 2) - d / 2, np.full(dim, L / 2) + d / 2])
    start = np.full(dim, L / 2)
    start[:2] = PLACEMENTS[where]
    across = dense.wrap_positions(np.array([start, start + d]), L, OFFSET)
    s_in = asm_rs.Simulation.from_state(inside, a, L, lees_edwards_offset=OFFSET, accuracy={"max_step": 1e-4})
    s_ac = asm_rs.Simulation.from_state(across, a, L, lees_edwards_offset=OFFSET, accuracy={"max_step": 1e-4})
    return s_in, s_ac, a.sum()


def image_relative_velocity(sim, i=0, k=1):
    """V_k' − V_i for the image k' of k nearest i: V_k + n_y L x̂."""
    R, V = sim.positions, sim.velocities
    raw = R[k] - R[i]
    ny = -np.round(raw[1] / sim.box_length)  # boxes up from k to its image
    rel = V[k] - V[i]
    rel[0] += ny * sim.box_length
    return rel


def pair_force(sim, i=0, k=1):
    for (a, b), f in zip(sim.contacts, sim.forces):
        if {int(a), int(b)} == {i, k}:
            return float(f)
    return 0.0


def assert_same_pair_state(s_in, s_ac, sigma, theta):
    f_exp = -sigma * np.cos(theta) * np.sin(theta) / 2
    f_in, f_ac = pair_force(s_in), pair_force(s_ac)
    # 1e-8 relative, floored at 1e-8 of the largest pair force σ/4 (see
    # test_analytic.force_tol).
    assert f_in == pytest.approx(f_exp, abs=1e-8 * max(f_exp, sigma / 4))
    assert f_ac == pytest.approx(f_in, rel=1e-10)
    np.testing.assert_allclose(s_ac.nonaffine_velocities, s_in.nonaffine_velocities, atol=1e-10)
    np.testing.assert_allclose(image_relative_velocity(s_ac), image_relative_velocity(s_in), atol=1e-9)
    d_in = dense.min_image(s_in.positions[1] - s_in.positions[0], L, s_in.lees_edwards_offset)
    d_ac = dense.min_image(s_ac.positions[1] - s_ac.positions[0], L, s_ac.lees_edwards_offset)
    np.testing.assert_allclose(d_ac, d_in, atol=1e-9)
    np.testing.assert_allclose(d_ac / np.linalg.norm(d_ac), direction(theta, len(d_ac)), atol=1e-8)
    for s in (s_in, s_ac):
        assert np.all((s.positions >= 0) & (s.positions < L))


@pytest.mark.parametrize("where", list(PLACEMENTS))
@pytest.mark.parametrize("dim", [2, 3])
def test_pair_through_face_equals_pair_inside(where, dim):
    theta0 = 2.4
    s_in, s_ac, sigma = pair_sims(theta0, where, dim, radii=(0.5, 0.7))
    raw = s_ac.positions[1] - s_ac.positions[0]
    assert np.max(np.abs(raw)) > L / 2, "the pair really is split by a face"
    assert len(s_ac.contacts) == 1
    assert_same_pair_state(s_in, s_ac, sigma, theta0)
    S = s_ac.constraint_matrix().toarray()
    np.testing.assert_allclose(S, s_in.constraint_matrix().toarray(), atol=1e-12)


@pytest.mark.parametrize("where", ["top", "bottom", "corner"])
def test_pair_through_face_after_offset_wraps(where):
    # cot θ0 = −1.5: the contact lasts 1.5 strain units; the offset (0.37 L
    # initially) wraps at strain 0.63.
    theta0 = np.arctan2(1.0, -1.5)
    s_in, s_ac, sigma = pair_sims(theta0, where)
    for s in (s_in, s_ac):
        s.run(0.6)
        s.run(0.6)
    assert s_ac.strain == pytest.approx(1.2, abs=1e-12)
    diff = s_ac.lees_edwards_offset - (OFFSET + 1.2 * L)
    assert abs(diff - L * np.round(diff / L)) < 1e-9
    theta = np.arctan2(1.0, -1.5 + 1.2)
    assert_same_pair_state(s_in, s_ac, sigma, theta)
    assert s_ac.events().num_rows == 0 and s_in.events().num_rows == 0


def test_chain_through_top_face_equals_chain_inside():
    u = direction(2.3)
    a = np.full(3, 0.5)
    inside = np.array([[5.0, 4.0], [5.0, 4.0] + u, [5.0, 4.0] + 2 * u])
    across = dense.wrap_positions(inside + np.array([3.0, 5.5]), L, OFFSET)
    s_in = asm_rs.Simulation.from_state(inside, a, L, lees_edwards_offset=OFFSET, accuracy={"max_step": 1e-4})
    s_ac = asm_rs.Simulation.from_state(across, a, L, lees_edwards_offset=OFFSET, accuracy={"max_step": 1e-4})
    for _ in range(3):
        _, fi, fa = dense.aligned_forces(s_in.contacts, s_in.forces, s_ac.contacts, s_ac.forces)
        assert len(fi) == 2 and np.all(fi > 0)
        np.testing.assert_allclose(fa, fi, rtol=1e-9)
        np.testing.assert_allclose(s_ac.nonaffine_velocities, s_in.nonaffine_velocities, atol=1e-9)
        s_in.run(0.2)
        s_ac.run(0.2)


def test_collision_through_top_face_after_offset_wraps():
    # Free pair whose collision goes through the top face, at strain 1.3
    # (after the offset has wrapped), against the same pair inside the box.
    dy = 0.8
    h = 0.6  # √(1 − dy²)
    gamma_c = 1.3
    dx0 = -h - dy * gamma_c
    d0 = np.array([dx0, dy])
    a = np.full(2, 0.5)
    inside = np.array([[5.0, 4.6], [5.0, 4.6] + d0])
    across = dense.wrap_positions(np.array([[6.0, L - 0.3], [6.0, L - 0.3] + d0]), L, OFFSET)
    sims = [asm_rs.Simulation.from_state(R, a, L, lees_edwards_offset=OFFSET, accuracy={"max_step": 1e-4}) for R in (inside, across)]
    evs = []
    for s in sims:
        s.run(1.6)
        ev = s.events().to_pylist()
        assert [e["kind"] for e in ev] == ["collision"]
        evs.append(ev[0])
    for e in evs:
        assert e["strain"] == pytest.approx(gamma_c, abs=1e-8)
        assert e["v_coll"] == pytest.approx(-h * dy, rel=1e-8)
        assert e["f_coll"] == pytest.approx(h * dy / 2, rel=1e-8)
    assert pair_force(sims[1]) == pytest.approx(pair_force(sims[0]), rel=1e-9)
    assert pair_force(sims[0]) > 0
