"""The dense reference (tests/dense.py) on hand-built configurations.

No engine needed: these pin the reference itself, so that the engine
cross-checks compare against something that is known to be right.
"""

import itertools

import numpy as np
import pytest

import dense

L = 10.0


def direction(theta):
    return np.array([np.cos(theta), np.sin(theta)])


def brute_force_lcp(N, v):
    """Unique solution of the LCP (N SPD) by enumerating all active sets."""
    nc = len(v)
    found = []
    for mask in itertools.product([False, True], repeat=nc):
        a = np.array(mask, dtype=bool)
        f = np.zeros(nc)
        if a.any():
            f[a] = np.linalg.solve(N[np.ix_(a, a)], -v[a])
        w = N @ f + v
        scale = np.max(np.abs(v))
        if np.all(f >= -1e-12 * scale) and np.all(w >= -1e-12 * scale):
            found.append(np.maximum(f, 0.0))
    assert found, "no active set satisfies the KKT conditions"
    for f in found[1:]:
        np.testing.assert_allclose(f, found[0], atol=1e-10)
    return found[0]


# --------------------------------------------------------------------------
# minimum image and wrapping
# --------------------------------------------------------------------------


def test_min_image_plain_periodic():
    d = dense.min_image([[9.7, 0.2], [-5.2, 4.9], [0.3, -9.6]], L, 0.0)
    np.testing.assert_allclose(d, [[-0.3, 0.2], [4.8, 4.9], [0.3, 0.4]], atol=1e-14)


def test_min_image_lees_edwards_by_hand():
    # k's image one box up sits at (x_k + δx, y_k + L) = (11.4, 10.3): 0.4 to
    # the right of and 0.5 above i.
    offset = 3.7
    Ri = np.array([1.0, 9.8])
    Rk = np.array([7.7, 0.3])
    np.testing.assert_allclose(dense.min_image(Rk - Ri, L, offset), [0.4, 0.5], atol=1e-13)
    np.testing.assert_allclose(dense.min_image(Ri - Rk, L, offset), [-0.4, -0.5], atol=1e-13)
    # The offset sign matters: with −δx the same pair is far apart.
    assert np.linalg.norm(dense.min_image(Rk - Ri, L, -offset)) > 2.0


def test_min_image_3d_and_antisymmetry():
    rng = np.random.default_rng(0)
    d = rng.uniform(-3 * L, 3 * L, size=(1000, 3))
    m = dense.min_image(d, L, 2.9)
    assert np.all(np.abs(m) <= L / 2 + 1e-12)
    np.testing.assert_allclose(dense.min_image(-d, L, 2.9), -m, atol=1e-12)
    # Each result differs from d by a lattice vector of the sheared lattice.
    ny = np.round((d[:, 1] - m[:, 1]) / L)
    dx = d[:, 0] - m[:, 0] - ny * 2.9
    np.testing.assert_allclose(dx / L, np.round(dx / L), atol=1e-12)
    np.testing.assert_allclose((d[:, 2] - m[:, 2]) / L, np.round((d[:, 2] - m[:, 2]) / L), atol=1e-12)


def test_wrap_positions_uses_image_convention():
    offset = 3.7
    R = np.array([[2.0, 10.3], [2.0, -0.4], [12.5, 5.0]])
    W = dense.wrap_positions(R, L, offset)
    # (2, 10.3) is one box up: the image of (2 − 3.7, 0.3) = (8.3, 0.3).
    # (2, −0.4) is one box down: the image of (2 + 3.7, 9.6).
    np.testing.assert_allclose(W, [[8.3, 0.3], [5.7, 9.6], [2.5, 5.0]], atol=1e-13)
    assert np.all((W >= 0) & (W < L))
    # Wrapping never changes a minimum-image displacement.
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        np.testing.assert_allclose(
            dense.min_image(W[b] - W[a], L, offset),
            dense.min_image(R[b] - R[a], L, offset),
            atol=1e-12,
        )


def test_affine_velocity():
    R = np.array([[1.0, 2.0], [3.0, 9.5]])
    np.testing.assert_allclose(dense.affine_velocity(R), [[2.0, 0.0], [9.5, 0.0]])
    np.testing.assert_allclose(
        dense.affine_velocity(R, kappa=-0.1), [[1.9, -0.2], [9.2, -0.95]], atol=1e-15
    )
    R3 = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(dense.affine_velocity(R3, 0.5), [[2.5, 1.0, 1.5]])


def test_packing_fraction():
    assert dense.packing_fraction([0.5, 0.7], 2.0, 2) == pytest.approx(np.pi * 0.74 / 4)
    assert dense.packing_fraction([0.5], 2.0, 3) == pytest.approx(4 / 3 * np.pi * 0.125 / 8)


# --------------------------------------------------------------------------
# contact detection and S
# --------------------------------------------------------------------------


def test_touching_pairs_tolerance_and_boundary():
    offset = 3.7
    # pair (0,1): gap +1e-10; (2,3): overlap −1e-10; (4,5): gap 1e-6 (not
    # touching); (6,7): touching only through the Lees–Edwards image.
    u = direction(2.3)
    R = np.zeros((8, 2))
    R[0] = [2.0, 2.0]
    R[1] = R[0] + (1.0 + 1e-10) * u
    R[2] = [6.0, 2.0]
    R[3] = R[2] + (1.0 - 1e-10) * u
    R[4] = [2.0, 6.0]
    R[5] = R[4] + (1.0 + 1e-6) * u
    R[6] = [5.0, 9.7]
    R[7] = R[6] + u  # above the top face
    R = dense.wrap_positions(R, L, offset)
    a = np.full(8, 0.5)
    pairs = dense.touching_pairs(R, a, L, offset)
    assert sorted(map(tuple, pairs.tolist())) == [(0, 1), (2, 3), (6, 7)]
    _, gaps, _ = dense.pair_gaps(R, a, L, offset, pairs)
    np.testing.assert_allclose(gaps, [1e-10, -1e-10, 0.0], atol=1e-14)
    assert dense.min_relative_gap(R, a, L, offset) == pytest.approx(-1e-10, abs=1e-14)


def test_build_S_layout_and_gamma():
    theta = 2.2
    R = np.array([[0.0, 0.0], [4.0, 4.0], [4.0, 4.0] + 1.2 * direction(theta)])
    R += 1.0
    a = np.array([0.3, 0.5, 0.7])
    S, n, r, gamma = dense.build_S(R, a, L, 0.0, [(1, 2)])
    assert S.shape == (1, 6)
    np.testing.assert_allclose(S[0], [0, 0, -np.cos(theta), -np.sin(theta), np.cos(theta), np.sin(theta)], atol=1e-15)
    np.testing.assert_allclose(n[0], direction(theta), atol=1e-15)
    assert r[0] == pytest.approx(1.2, rel=1e-14)
    assert gamma[0] == pytest.approx(1.2 * np.cos(theta) * np.sin(theta), rel=1e-13)
    # Inside the box, γ = S V^f.
    np.testing.assert_allclose(S @ dense.affine_velocity(R).ravel(), gamma, rtol=1e-13)
    # Reversing the pair flips n and swaps the blocks: the row, γ and r stay.
    S2, n2, r2, gamma2 = dense.build_S(R, a, L, 0.0, [(2, 1)])
    np.testing.assert_allclose(n2, -n, atol=1e-15)
    np.testing.assert_allclose(S2, S, atol=1e-15)
    np.testing.assert_allclose(gamma2, gamma, rtol=1e-13)


def test_gamma_across_boundary_is_image_radial_velocity():
    # A pair touching through the top face with offset: γ_c is the radial
    # relative affine velocity of k's image, not S V^f of wrapped positions.
    offset = 0.37 * L
    theta = 2.4
    R = dense.wrap_positions(np.array([[3.0, 9.8], [3.0, 9.8] + direction(theta)]), L, offset)
    a = np.full(2, 0.5)
    S, n, r, gamma = dense.build_S(R, a, L, offset, [(0, 1)])
    image = R[0] + r[0] * n[0]
    rel = dense.affine_velocity(image[None])[0] - dense.affine_velocity(R[:1])[0]
    assert gamma[0] == pytest.approx(n[0] @ rel, rel=1e-12)
    assert gamma[0] == pytest.approx(np.cos(theta) * np.sin(theta), rel=1e-12)
    naive = S @ dense.affine_velocity(R).ravel()
    assert abs(naive[0] - gamma[0]) > 1.0  # differs by n_x n_y L


# --------------------------------------------------------------------------
# forces
# --------------------------------------------------------------------------


@pytest.mark.parametrize("theta", [0.3, 1.2, np.pi / 2 + 0.1, 3 * np.pi / 4, 2.9, 5.0])
@pytest.mark.parametrize("radii", [(0.5, 0.5), (0.5, 0.7)])
def test_two_touching_disks(theta, radii):
    a = np.array(radii)
    r = a.sum()
    R = np.array([[5.0, 5.0], [5.0, 5.0] + r * direction(theta)])
    st = dense.solve_state(R, a, L, 0.0)
    assert st["pairs"].tolist() == [[0, 1]]
    expected = max(-r * np.cos(theta) * np.sin(theta) / 2, 0.0)
    assert st["f"][0] == pytest.approx(expected, rel=1e-12, abs=1e-15)
    # Non-affine velocities: −f n on i, +f n on k; the pair then has zero
    # radial relative velocity when in compression.
    n = direction(theta)
    np.testing.assert_allclose(st["V_na"], [-expected * n, expected * n], atol=1e-14)
    rel = st["V"][1] - st["V"][0]
    if expected > 0:
        assert rel @ n == pytest.approx(0.0, abs=1e-13)
    else:
        assert rel @ n > 0


@pytest.mark.parametrize("theta", [3 * np.pi / 4, 2.0, 2.8])
def test_chain_of_three(theta):
    u = direction(theta)
    R = np.array([[5.0, 5.0], [5.0, 5.0] + u, [5.0, 5.0] + 2 * u])
    a = np.full(3, 0.5)
    st = dense.solve_state(R, a, L, 0.0)
    assert sorted(map(tuple, st["pairs"].tolist())) == [(0, 1), (1, 2)]
    # N = [[2, −1], [−1, 2]], γ = cosθ sinθ (1, 1) → f = −cosθ sinθ (1, 1).
    np.testing.assert_allclose(st["f"], -np.cos(theta) * np.sin(theta) * np.ones(2), rtol=1e-12)
    if theta == 3 * np.pi / 4:
        np.testing.assert_allclose(st["f"], [0.5, 0.5], rtol=1e-12)
    np.testing.assert_allclose(st["V_na"][1], 0.0, atol=1e-14)
    assert st["power"] == pytest.approx(-st["f"] @ st["gamma"], rel=1e-12)


def test_one_contact_in_tension_gets_zero_force():
    # Particle 0 touches 1 along 3π/4 (compressive) and 2 along π/3
    # (extensional). The unconstrained −N⁻¹γ has f_2 < 0; the LCP gives
    # f = (1/4, 0) and a separating pair 2.
    R = np.array([[5.0, 5.0], [5.0, 5.0] + direction(3 * np.pi / 4), [5.0, 5.0] + direction(np.pi / 3)])
    a = np.full(3, 0.5)
    pairs = np.array([[0, 1], [0, 2]])
    S, n, r, gamma = dense.build_S(R, a, L, 0.0, pairs)
    N = S @ S.T
    naive = -np.linalg.solve(N, gamma)
    assert naive[1] < 0
    f = dense.lcp_forces(S, gamma)
    np.testing.assert_allclose(f, [0.25, 0.0], atol=1e-13)
    w = N @ f + gamma
    assert w[0] == pytest.approx(0.0, abs=1e-13)
    assert w[1] > 0.1
    np.testing.assert_allclose(f, brute_force_lcp(N, gamma), atol=1e-12)


def test_check_kkt_rejects_wrong_solutions():
    R = np.array([[5.0, 5.0], [5.0, 5.0] + direction(3 * np.pi / 4), [5.0, 5.0] + direction(np.pi / 3)])
    S, n, r, gamma = dense.build_S(R, np.full(3, 0.5), L, 0.0, [(0, 1), (0, 2)])
    N = S @ S.T
    dense.check_kkt(N, gamma, np.array([0.25, 0.0]))
    for bad in ([0.25 + 1e-6, 0.0], [0.25, 1e-6], -np.linalg.solve(N, gamma), [0.0, 0.0]):
        with pytest.raises(dense.LCPError):
            dense.check_kkt(N, gamma, np.array(bad))


def test_pair_across_lees_edwards_boundary_matches_interior_pair():
    offset = 0.37 * L
    theta = 2.5
    a = np.array([0.5, 0.7])
    r = a.sum()
    inside = np.array([[5.0, 5.0], [5.0, 5.0] + r * direction(theta)])
    across = dense.wrap_positions(np.array([[9.5, 9.7], [9.5, 9.7] + r * direction(theta)]), L, offset)
    assert across[1, 1] < 1.0 and across[0, 1] > 9.0  # really straddles y = L
    s_in = dense.solve_state(inside, a, L, 0.0)
    s_ac = dense.solve_state(across, a, L, offset)
    assert s_ac["pairs"].tolist() == [[0, 1]]
    np.testing.assert_allclose(s_ac["n"], s_in["n"], atol=1e-12)
    np.testing.assert_allclose(s_ac["r"], s_in["r"], rtol=1e-12)
    np.testing.assert_allclose(s_ac["gamma"], s_in["gamma"], rtol=1e-11)
    np.testing.assert_allclose(s_ac["S"], s_in["S"], atol=1e-12)
    np.testing.assert_allclose(s_ac["f"], -r * np.cos(theta) * np.sin(theta) / 2 * np.ones(1), rtol=1e-11)
    np.testing.assert_allclose(s_ac["V_na"], s_in["V_na"], atol=1e-12)
    # Relative velocity of k's image (velocity + L x̂ one box up) matches.
    rel_ac = s_ac["V"][1] + np.array([L, 0.0]) - s_ac["V"][0]
    np.testing.assert_allclose(rel_ac, s_in["V"][1] - s_in["V"][0], atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_tree_cluster_against_brute_force(dim, seed):
    rng = np.random.default_rng(seed)
    R, a, edges = dense.random_tree_cluster(rng, 9, dim, centre=np.full(dim, L / 2))
    pairs = dense.touching_pairs(R, a, L, 0.0)
    assert sorted(map(tuple, pairs.tolist())) == sorted(map(tuple, edges.tolist()))
    for kappa in (0.0, -0.3, 0.4):
        S, n, r, gamma = dense.build_S(R, a, L, 0.0, pairs)
        v = gamma + kappa * r
        f = dense.lcp_forces(S, v)
        np.testing.assert_allclose(f, brute_force_lcp(S @ S.T, v), atol=1e-11)
        # Power balance: |V_na|² = fᵀNf = −fᵀ(γ + κ r).
        vna = S.T @ f
        assert vna @ vna == pytest.approx(-f @ v, rel=1e-11, abs=1e-14)
        assert dense.forces_unique(S, f)


@pytest.mark.parametrize("dim", [2, 3])
def test_cluster_translated_across_corner_gives_same_state(dim):
    # Lees–Edwards translation invariance: shifting a cluster through the
    # corner of the box (with an offset) changes nothing relative.
    rng = np.random.default_rng(11)
    offset = 0.37 * L
    R, a, _ = dense.random_tree_cluster(rng, 8, dim, centre=np.full(dim, L / 2))
    shifted = dense.wrap_positions(R + L / 2 - 0.3, L, offset)
    s0 = dense.solve_state(R, a, L, offset)
    s1 = dense.solve_state(shifted, a, L, offset)
    assert np.array_equal(s0["pairs"], s1["pairs"])
    assert s0["f"].max() > 0.05
    np.testing.assert_allclose(s1["f"], s0["f"], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(s1["V_na"], s0["V_na"], atol=1e-11)
    assert s1["shear_stress"] == pytest.approx(s0["shear_stress"], rel=1e-10)
    assert s1["pressure"] == pytest.approx(s0["pressure"], rel=1e-10)


def test_aligned_forces_matches_unordered_pairs():
    keys, fa, fb = dense.aligned_forces([[0, 1], [3, 2]], [1.0, 2.0], [[2, 3], [4, 5]], [2.5, 0.0])
    assert keys == [(0, 1), (2, 3), (4, 5)]
    np.testing.assert_array_equal(fa, [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(fb, [0.0, 2.5, 0.0])
    with pytest.raises(ValueError):
        dense.aligned_forces([[0, 1], [1, 0]], [1.0, 1.0], [], [])
