"""Engine states against the dense reference, recomputed from geometry alone.

Each configuration is prepared once (module scope) and sampled right after
``prepare`` and after several ``run(0.01)`` calls; every test then checks every
sample.
"""

import numpy as np
import pytest
import scipy.sparse

import asm_rs
import dense

CONFIGS = {
    "2d-p10": dict(dim=2, n=64, pressure=10.0, seed=1),
    "2d-p100": dict(dim=2, n=128, pressure=100.0, seed=12),
    "2d-phi0.80": dict(dim=2, n=64, phi=0.80, seed=3),
    "3d-p10": dict(dim=3, n=128, pressure=10.0, seed=4),
    "3d-p100": dict(dim=3, n=128, pressure=100.0, seed=5),
    "3d-phi0.58": dict(dim=3, n=128, phi=0.58, seed=6),
}
N_RUNS = 4
RUN_STRAIN = 0.01


@pytest.fixture(scope="module", params=list(CONFIGS), ids=list(CONFIGS))
def samples(request):
    cfg = CONFIGS[request.param]
    sim = asm_rs.Simulation.prepare(**cfg, equilibration_strain=0.2)
    out = [dense.snapshot(sim)]
    for _ in range(N_RUNS):
        sim.run(RUN_STRAIN)
        out.append(dense.snapshot(sim))
    return request.param, cfg, out


def geometry(s):
    return s["positions"], s["radii"], s["box_length"], s["offset"]


def test_state_shapes_and_metadata(samples):
    name, cfg, snaps = samples
    s0 = snaps[0]
    for s in snaps:
        n, D = cfg["n"], cfg["dim"]
        assert s["dim"] == D and s["n"] == n
        assert s["positions"].shape == (n, D)
        assert s["velocities"].shape == (n, D)
        assert s["nonaffine"].shape == (n, D)
        assert s["radii"].shape == (n,)
        assert s["contacts"].shape[1] == 2
        assert s["forces"].shape == (len(s["contacts"]),)
        assert np.all((s["positions"] >= 0) & (s["positions"] < s["box_length"]))
        assert s["ensemble"] == ("pressure" if "pressure" in cfg else "volume")
        assert s["packing_fraction"] == pytest.approx(
            dense.packing_fraction(s["radii"], s["box_length"], D), rel=1e-12
        )
        # Dense enough that the checks below test something.
        assert len(s["contacts"]) > n // 2
        assert s["pressure"] > 0
    strains = [s["strain"] for s in snaps]
    np.testing.assert_allclose(np.diff(strains), RUN_STRAIN, rtol=1e-9)
    assert s0["radii"].min() > 0


def test_contacts_are_touching_pairs(samples):
    _, _, snaps = samples
    for s in snaps:
        c = s["contacts"]
        assert np.all(c[:, 0] != c[:, 1])
        keys = {dense.pair_key(i, k) for i, k in c}
        assert len(keys) == len(c), "a pair is listed twice"
        _, gaps, sig = dense.pair_gaps(*geometry(s), c)
        assert np.max(np.abs(gaps) / sig) < 1e-8


def test_forces_equal_dense_lcp(samples):
    _, _, snaps = samples
    for s in snaps:
        st = dense.solve_state(*geometry(s), kappa=s["kappa"])
        keys, fe, fd = dense.aligned_forces(s["contacts"], s["forces"], st["pairs"], st["f"])
        if dense.forces_unique(st["S"], st["f"]):
            err = np.linalg.norm(fe - fd) / np.linalg.norm(fd)
            assert err <= 1e-8, f"strain {s['strain']}: |Δf|/|f| = {err:.2e}"
        # Velocities are unique even when forces are not.
        scale = np.linalg.norm(st["V_na"])
        assert np.linalg.norm(s["nonaffine"] - st["V_na"]) <= 1e-8 * scale


def test_constraint_matrix_equals_dense_S(samples):
    _, cfg, snaps = samples
    for s in snaps:
        M = s["constraint_matrix"]
        assert scipy.sparse.issparse(M) and M.format == "csr"
        assert M.shape == (len(s["contacts"]), cfg["n"] * cfg["dim"])
        S, *_ = dense.build_S(*geometry(s), s["contacts"])
        np.testing.assert_allclose(M.toarray(), S, rtol=0, atol=1e-12)


def test_nonaffine_velocity_is_St_f(samples):
    _, _, snaps = samples
    for s in snaps:
        S = s["constraint_matrix"]
        vna = s["nonaffine"].ravel()
        assert np.linalg.norm(vna - S.T @ s["forces"]) <= 1e-12 * np.linalg.norm(vna)
        vf = dense.affine_velocity(s["positions"], s["kappa"])
        scale = np.max(np.abs(s["velocities"]))
        np.testing.assert_allclose(s["velocities"] - vf, s["nonaffine"], rtol=0, atol=1e-13 * scale)


def test_power_balance_and_stress_formulas(samples):
    _, cfg, snaps = samples
    D = cfg["dim"]
    for s in snaps:
        _, _, r, gamma = dense.build_S(*geometry(s), s["contacts"])
        f = s["forces"]
        omega = s["box_length"] ** D
        power = float(np.sum(s["nonaffine"] ** 2))
        work = -float(f @ (gamma + s["kappa"] * r))
        assert power == pytest.approx(work, rel=1e-10)
        p = float(r @ f) / (D * omega)
        sigma = -float(gamma @ f) / omega
        assert s["pressure"] == pytest.approx(p, rel=1e-12)
        assert s["shear_stress"] == pytest.approx(sigma, rel=1e-12, abs=1e-12 * p)
        if s["ensemble"] == "volume":
            assert s["kappa"] == 0.0
            assert power == pytest.approx(s["shear_stress"] * omega, rel=1e-10)
        else:
            assert power == pytest.approx((sigma - s["kappa"] * D * p) * omega, rel=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("p_cold", [1.0, 0.1])
def test_cold_start_with_many_openings_equals_dense_lcp(dim, p_cold):
    """A packing prepared at p = 100 read back at a pressure 100 or 1000 times lower: the
    box dilates (κ > 0) and a quarter to a half of the touching pairs open in one LCP, the
    bulk exchanges of its active set (block principal pivoting) at work. The forces equal the
    dense LCP at the engine's κ, and the pressure is the target."""
    sim = asm_rs.Simulation.prepare(dim=dim, n=128, pressure=100.0, seed=5, equilibration_strain=0.05)
    s = dense.snapshot(sim)
    cold = asm_rs.Simulation.from_state(s["positions"], s["radii"], s["box_length"],
                                        lees_edwards_offset=s["offset"], ensemble="pressure",
                                        pressure=p_cold, max_compression_rate=1e3)
    c = dense.snapshot(cold)
    assert len(s["contacts"]) - len(c["contacts"]) >= 50
    assert c["kappa"] > 0
    assert c["pressure"] == pytest.approx(p_cold, rel=1e-12)
    st = dense.solve_state(*geometry(c), kappa=c["kappa"])
    _, fe, fd = dense.aligned_forces(c["contacts"], c["forces"], st["pairs"], st["f"])
    assert dense.forces_unique(st["S"], st["f"])
    assert np.linalg.norm(fe - fd) <= 1e-8 * np.linalg.norm(fd)
    assert np.linalg.norm(c["nonaffine"] - st["V_na"]) <= 1e-8 * np.linalg.norm(st["V_na"])


@pytest.mark.parametrize("dim, n, seed", [(2, 64, 7), (3, 128, 8)], ids=["2d", "3d"])
def test_collision_response_equals_dense_solve(dim, n, seed):
    """Each collision's linear response against the dense solve of N x = e_new on the network
    it was computed on (every old contact kept, the new one added: docs/observables.md §2), at
    the positions logged with it: Ω_v = x_new, Δf = −v_coll x, Ω_c = |Δf|²/f_coll², and
    δσ = −γ·Δf/Ω. (The LCP starts on the same matrix, so this checks what the LCP is given too.)"""
    sim = asm_rs.Simulation.prepare(dim=dim, n=n, pressure=100.0, seed=seed, equilibration_strain=0.05)
    sim.set_observe(response_every=1, fields_every=1)
    sim.reset_log()
    sim.run(0.03)
    c = sim._sim.event_columns(take=False)
    checked = 0
    for j, f in enumerate(c["fields"]):
        if f is None or c["singular"][j]:
            continue
        pairs = [tuple(p) for p in f["contacts"]]
        at = pairs.index((c["i"][j], c["k"][j]))
        S, _, _, gamma = dense.build_S(f["positions"], sim.radii, f["box_length"], f["offset"], f["contacts"])
        x = np.linalg.solve(S @ S.T, np.eye(len(pairs))[at])
        df = -c["v_coll"][j] * x
        assert c["omega_v"][j] == pytest.approx(x[at], rel=1e-9)
        np.testing.assert_allclose(f["delta_f"], df, rtol=1e-9, atol=1e-9 * np.abs(df).max())
        assert c["omega_c"][j] == pytest.approx(float(df @ df) / df[at] ** 2, rel=1e-9)
        volume = f["box_length"] ** dim
        assert c["delta_sigma"][j] == pytest.approx(-float(gamma @ df) / volume, rel=1e-9, abs=1e-12 * np.abs(gamma @ np.abs(df)) / volume)
        checked += 1
    assert checked >= 10


@pytest.mark.parametrize("solver", ["pcg", "reuse"])
def test_measuring_the_response_leaves_the_trajectory_alone(solver):
    """The response is solved aside (`pcg`: after the LCP, on the factor the LCP leaves; a
    direct policy: before it, the LCP then starting on its factor): a run that measures it at
    every collision makes the same collisions at the same strains, and ends at the same
    positions and forces, bit for bit, as one that does not."""
    base = asm_rs.Simulation.prepare(dim=3, n=128, pressure=100.0, seed=8, equilibration_strain=0.05)
    runs = {}
    for measure in (True, False):
        sim = asm_rs.Simulation.from_state(base.positions, base.radii, base.box_length, lees_edwards_offset=base.lees_edwards_offset,
                                           ensemble="pressure", pressure=100.0, solver=solver)
        sim.set_observe(response_every=int(measure))
        sim.reset_log()
        sim.run(0.02)
        runs[measure] = (sim, sim._sim.event_columns(take=False))
    (m, cm), (b, cb) = runs[True], runs[False]
    collided = np.asarray(cm["is_collision"])
    assert collided.sum() >= 20 and m.stats()["responses"] >= 20 and b.stats()["responses"] == 0
    for col in ("is_collision", "strain", "i", "k", "v_coll", "n_opened"):
        assert np.array_equal(np.asarray(cm[col]), np.asarray(cb[col]), equal_nan=col == "v_coll"), col  # v_coll: NaN at openings
    assert np.array_equal(m.positions, b.positions) and np.array_equal(m.contacts, b.contacts) and np.array_equal(m.forces, b.forces)
    assert np.isfinite(np.asarray(cm["omega_v"])[collided]).all() and np.isnan(np.asarray(cb["omega_v"])).all()
