"""Dense NumPy/SciPy reference for the affine solvent model (tests only).

Everything here is computed from positions, radii, box side and Lees–Edwards
offset alone, with the conventions of shared/DESIGN.md §1:

- minimum image of d = R_k − R_i: n_y = round(d_y/L); d_y −= n_y L;
  d_x −= n_y δx; then d_x −= L round(d_x/L) (and likewise z in 3D);
- contact c = (i, k): n_c = d/|d| points from i to the image of k, r_c = |d|;
- S (N_c × ND): +n_c in k's block, −n_c in i's block;
- affine strain vector γ_c = r_c n_cx n_cy (the image Δy, not the wrapped one);
- forces: the LCP f = argmin_{f≥0} ½ fᵀNf + fᵀ v, v = γ + κ r, N = S Sᵀ,
  solved as a non-negative least-squares problem and checked against its KKT
  conditions.

It is deliberately O(N²) and dense: slow, simple and independent of the engine.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.optimize import nnls


class LCPError(RuntimeError):
    """The reference LCP solve failed or its KKT conditions do not hold."""


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------


def min_image(d, L, offset):
    """Lees–Edwards minimum image of displacement(s) d (shape (..., D))."""
    d = np.array(d, dtype=np.float64, copy=True)
    ny = np.round(d[..., 1] / L)
    d[..., 1] -= ny * L
    d[..., 0] -= ny * offset
    d[..., 0] -= L * np.round(d[..., 0] / L)
    if d.shape[-1] == 3:
        d[..., 2] -= L * np.round(d[..., 2] / L)
    return d


def wrap_positions(positions, L, offset):
    """Map positions into [0, L)^D with Lees–Edwards images.

    A point at y + L is the image of the particle at (x − δx, y): the image of
    a particle one box up in y sits at x + δx.
    """
    R = np.array(positions, dtype=np.float64, copy=True)
    ny = np.floor(R[:, 1] / L)
    R[:, 1] -= ny * L
    R[:, 0] -= ny * offset
    R -= L * np.floor(R / L)
    # floor() of a tiny negative number gives R == L after the subtraction.
    R[R >= L] -= L
    R[R < 0.0] = 0.0
    return R


def cluster_centre(positions, L, offset):
    """Centre of a compact cluster (smaller than L/2), unwrapped around particle 0."""
    R = np.asarray(positions, dtype=np.float64)
    return R[0] + min_image(R - R[0], L, offset).mean(axis=0)


def all_pairs(n):
    """Index arrays (i, k), i < k, of all pairs of n particles."""
    i, k = np.triu_indices(n, 1)
    return i.astype(np.int64), k.astype(np.int64)


def pair_gaps(positions, radii, L, offset, pairs=None):
    """Gaps h = |d| − (a_i + a_k) at the minimum image, for pairs (default all).

    Returns (pairs (M, 2) int64, gaps (M,), contact distances a_i + a_k (M,)).
    """
    R = np.asarray(positions, dtype=np.float64)
    a = np.asarray(radii, dtype=np.float64)
    if pairs is None:
        i, k = all_pairs(len(a))
    else:
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        i, k = pairs[:, 0], pairs[:, 1]
    d = min_image(R[k] - R[i], L, offset)
    sigma = a[i] + a[k]
    gaps = np.linalg.norm(d, axis=1) - sigma
    return np.stack([i, k], axis=1), gaps, sigma


def touching_pairs(positions, radii, L, offset, tol=1e-8):
    """Pairs (i < k) with |gap| < tol·(a_i + a_k), as an (M, 2) int64 array."""
    pairs, gaps, sigma = pair_gaps(positions, radii, L, offset)
    return pairs[np.abs(gaps) < tol * sigma]


def min_relative_gap(positions, radii, L, offset):
    """min over all pairs of gap/(a_i + a_k); negative means overlap."""
    _, gaps, sigma = pair_gaps(positions, radii, L, offset)
    return float(np.min(gaps / sigma)) if len(gaps) else np.inf


def build_S(positions, radii, L, offset, pairs):
    """Dense constraint matrix and contact geometry for the given pairs.

    Returns (S (N_c, N·D), n (N_c, D), r (N_c,), gamma (N_c,)). Row c of S holds
    +n_c in columns k·D … k·D+D−1 and −n_c in i's columns.
    """
    R = np.asarray(positions, dtype=np.float64)
    N, D = R.shape
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    i, k = pairs[:, 0], pairs[:, 1]
    d = min_image(R[k] - R[i], L, offset)
    r = np.linalg.norm(d, axis=1)
    n = d / r[:, None] if len(r) else d
    S = np.zeros((len(pairs), N * D))
    rows = np.arange(len(pairs))
    for a in range(D):
        S[rows, k * D + a] += n[:, a]
        S[rows, i * D + a] -= n[:, a]
    gamma = r * n[:, 0] * n[:, 1] if len(r) else np.zeros(0)
    return S, n, r, gamma


def affine_velocity(positions, kappa=0.0):
    """Solvent velocity V^f(R) = y x̂ + κ R at (wrapped) positions, shape (N, D)."""
    R = np.asarray(positions, dtype=np.float64)
    V = kappa * R
    V[:, 0] += R[:, 1]
    return V


def packing_fraction(radii, L, dim):
    """Σ particle volume / L^D."""
    a = np.asarray(radii, dtype=np.float64)
    if dim == 2:
        return float(np.pi * np.sum(a**2) / L**2)
    return float(4.0 / 3.0 * np.pi * np.sum(a**3) / L**3)


# --------------------------------------------------------------------------
# the LCP
# --------------------------------------------------------------------------


def kkt_residuals(N, v, f):
    """Residuals of the LCP KKT conditions for f, with w = N f + v.

    Returns (min f, min w, max |f_c w_c|), made dimensionless by the velocity
    scale |v|_∞ and, for the complementarity product, the force scale |f|_∞
    (forces grow like p while velocities do not, so |v|_∞² is not the scale of
    f·w: at p = 100 its round-off floor alone is near 1e-9 |v|_∞²).
    """
    f = np.asarray(f, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if len(f) == 0:
        return 0.0, 0.0, 0.0
    scale = max(float(np.max(np.abs(v))), 1e-300)
    w = N @ f + v
    return (
        float(np.min(f)) / scale,
        float(np.min(w)) / scale,
        float(np.max(np.abs(f * w))) / max(scale * float(np.max(np.abs(f))), 1e-300),
    )


def check_kkt(N, v, f, tol=1e-9):
    """Raise LCPError unless f ≥ 0, w = N f + v ≥ −tol, |f·w| ≤ tol (scaled)."""
    fmin, wmin, comp = kkt_residuals(N, v, f)
    if fmin < 0.0 or wmin < -tol or comp > tol:
        raise LCPError(
            f"KKT violated: min f = {fmin:.3e}, min w = {wmin:.3e}, "
            f"max |f w| = {comp:.3e} (tol {tol:.1e})"
        )


def lcp_forces(S, vf, tol=1e-9):
    """Contact forces f = argmin_{f≥0} ½ fᵀ S Sᵀ f + fᵀ vf, by NNLS.

    vf is the contact-space affine vector (γ + κ r, length N_c). With u any
    particle-space vector with S u = vf (the minimum-norm one here), the LCP
    objective is ½|Sᵀf + u|² + const, so f = nnls(Sᵀ, −u). For a state with
    no boundary-crossing contact, u is just V^f up to a null vector of S; the
    lstsq step makes Lees–Edwards images come out right.
    """
    S = np.asarray(S, dtype=np.float64)
    vf = np.asarray(vf, dtype=np.float64)
    nc = S.shape[0]
    if nc == 0:
        return np.zeros(0)
    u, *_ = np.linalg.lstsq(S, vf, rcond=None)
    resid = np.linalg.norm(S @ u - vf)
    if resid > 1e-10 * max(np.linalg.norm(vf), 1e-300):
        raise LCPError(
            "affine vector not in the range of S (self-stress with a load on "
            f"it); |S u − v| = {resid:.3e}"
        )
    f, _ = nnls(S.T, -u, maxiter=50 * nc + 100)
    f = _polish(S, u, f)
    check_kkt(S @ S.T, vf, f, tol)
    return f


def _polish(S, u, f):
    """Re-solve the least-squares problem on NNLS's active set (QR on S_Aᵀ).

    NNLS stops at its own tolerance and can keep a contact whose exact force on
    the active set is not positive; such contacts leave the set and the solve
    is repeated. Keeps the NNLS answer if no clean active set is found.
    """
    active = f > 0.0
    for _ in range(10):
        if not np.any(active):
            return f
        fa, *_ = np.linalg.lstsq(S[active].T, -u, rcond=None)
        if np.all(fa > 0.0):
            g = np.zeros_like(f)
            g[active] = fa
            return g
        idx = np.flatnonzero(active)
        active[idx[fa <= 0.0]] = False
    return f


def forces_unique(S, f, rtol=1e-9):
    """Whether the active rows of S are independent (so forces are unique)."""
    active = np.asarray(f) > 0.0
    if not np.any(active):
        return True
    sv = scipy.linalg.svdvals(S[active])
    return bool(sv.min() > rtol * sv.max())


def free_self_stresses(S, r=None):
    """Orthonormal basis (columns) of the states of self-stress z (Sᵀz = 0) of the rows of S;
    with r (constant pressure), only those with ⟨r|z⟩ = 0: a self-stress carrying pressure
    has its amplitude fixed by the target."""
    Z = scipy.linalg.null_space(np.asarray(S, dtype=np.float64).T)
    if r is not None and Z.shape[1]:
        t = Z.T @ np.asarray(r, dtype=np.float64)
        if np.linalg.norm(t) > 1e-12 * np.linalg.norm(r):
            Z = Z @ scipy.linalg.null_space(t[None, :])
    return Z


def min_norm_residual(Z, f):
    """How far f ≥ 0 is from the least-norm point of {f + Z c ≥ 0}, relative to |f|: the
    optimality condition is Zᵀf = Zᵀμ with μ ≥ 0 on the zero forces, and this is the
    smallest |Zᵀ(f − μ)|/|f| over such μ (0 for the least-norm forces)."""
    f = np.asarray(f, dtype=np.float64)
    fn = np.linalg.norm(f)
    if Z.shape[1] == 0 or fn == 0.0:
        return 0.0
    g = Z.T @ f
    zero = f <= 1e-12 * np.abs(f).max()
    if not np.any(zero):
        return float(np.linalg.norm(g) / fn)
    _, res = nnls(Z[zero].T, g)
    return float(res / fn)


def solve_state(positions, radii, L, offset, kappa=0.0, tol=1e-8, pairs=None):
    """The exact instantaneous ASM state from geometry alone.

    pairs defaults to touching_pairs(..., tol). Returns a dict with pairs, S,
    n, r, gamma, f, V_na (N, D), V (N, D), pressure, shear_stress, power.
    """
    R = np.asarray(positions, dtype=np.float64)
    N, D = R.shape
    if pairs is None:
        pairs = touching_pairs(R, radii, L, offset, tol)
    S, n, r, gamma = build_S(R, radii, L, offset, pairs)
    f = lcp_forces(S, gamma + kappa * r)
    vna = (S.T @ f).reshape(N, D)
    omega = L**D
    return dict(
        pairs=np.asarray(pairs, dtype=np.int64).reshape(-1, 2),
        S=S,
        n=n,
        r=r,
        gamma=gamma,
        f=f,
        V_na=vna,
        V=affine_velocity(R, kappa) + vna,
        pressure=float(r @ f) / (D * omega),
        shear_stress=-float(gamma @ f) / omega,
        power=float(np.sum(vna**2)),
    )


# --------------------------------------------------------------------------
# comparing contact lists
# --------------------------------------------------------------------------


def pair_key(i, k):
    """Unordered pair key."""
    i, k = int(i), int(k)
    return (i, k) if i < k else (k, i)


def aligned_forces(pairs_a, f_a, pairs_b, f_b):
    """Forces of two contact lists on the union of their (unordered) pairs.

    A pair absent from one list counts as force 0 there. Returns
    (keys, fa, fb). Raises ValueError on a pair listed twice.
    """
    maps = []
    for pairs, f in ((pairs_a, f_a), (pairs_b, f_b)):
        m = {}
        for (i, k), fc in zip(np.asarray(pairs).reshape(-1, 2), np.asarray(f)):
            key = pair_key(i, k)
            if key in m:
                raise ValueError(f"pair {key} listed twice")
            m[key] = float(fc)
        maps.append(m)
    keys = sorted(set(maps[0]) | set(maps[1]))
    fa = np.array([maps[0].get(key, 0.0) for key in keys])
    fb = np.array([maps[1].get(key, 0.0) for key in keys])
    return keys, fa, fb


# --------------------------------------------------------------------------
# hand-built configurations
# --------------------------------------------------------------------------


def random_tree_cluster(rng, n, dim, radii=(0.5, 0.7), centre=None, clearance=1e-3,
                        max_tries=10000):
    """A cluster of n particles grown by touching one existing particle at a time.

    Each new particle touches exactly one earlier one (a tree of contacts, so
    S has independent rows and the forces are unique); every other pair keeps a
    gap of at least clearance·(a_i + a_k). Positions are unwrapped, around
    centre (default origin). Returns (positions (n, dim), radii (n,), edges).
    """
    a = rng.choice(np.asarray(radii, dtype=np.float64), size=n)
    R = np.zeros((n, dim))
    edges = []
    for m in range(1, n):
        for _ in range(max_tries):
            j = int(rng.integers(m))
            u = rng.normal(size=dim)
            u /= np.linalg.norm(u)
            p = R[j] + (a[j] + a[m]) * u
            dist = np.linalg.norm(R[:m] - p, axis=1)
            sig = a[:m] + a[m]
            others = np.arange(m) != j
            if np.all(dist[others] >= (1.0 + clearance) * sig[others]):
                R[m] = p
                edges.append((j, m))
                break
        else:
            raise RuntimeError("could not grow the cluster")
    if centre is not None:
        R += np.asarray(centre, dtype=np.float64)
    return R, a, np.array(edges, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------
# engine snapshots (duck-typed: anything with the Simulation properties)
# --------------------------------------------------------------------------


def snapshot(sim):
    """Copy of a simulation's observable state, for comparing later."""
    return dict(
        dim=int(sim.dim),
        n=int(sim.n),
        ensemble=str(sim.ensemble),
        target_pressure=sim.target_pressure,
        strain=float(sim.strain),
        positions=np.array(sim.positions, dtype=np.float64),
        radii=np.array(sim.radii, dtype=np.float64),
        box_length=float(sim.box_length),
        offset=float(sim.lees_edwards_offset),
        contacts=np.array(sim.contacts, dtype=np.int64).reshape(-1, 2),
        forces=np.array(sim.forces, dtype=np.float64),
        velocities=np.array(sim.velocities, dtype=np.float64),
        nonaffine=np.array(sim.nonaffine_velocities, dtype=np.float64),
        pressure=float(sim.pressure),
        shear_stress=float(sim.shear_stress),
        packing_fraction=float(sim.packing_fraction),
        kappa=float(sim.dilation_rate),
        constraint_matrix=sim.constraint_matrix(),
    )
