"""The two cheaper methods against the exact engine: fixed steps of hard contacts
(``integrator="steps"``) and soft contacts (``model="soft"``). Each converges to the exact
trajectory at its order, each step satisfies its own equations (checked here with numpy),
and what the methods cannot give is refused with a typed error."""

from __future__ import annotations

import math

import numpy as np
import pytest

import asm_rs
from asm_rs import InputError

DX0, DY = -2.0, 0.6
#: the free pair's collision and opening strains, by hand (tests/test_analytic.py)
G_COLL = (-(1 - DY * DY) ** 0.5 - DX0) / DY
G_OPEN = G_COLL - (DX0 + DY * G_COLL) / DY


def free_pair(**kw: object) -> asm_rs.Simulation:
    return asm_rs.Simulation.from_state(np.array([[6.0, 6.0], [6.0 + DX0, 6.0 + DY]]), np.array([0.5, 0.5]), 12.0, **kw)  # type: ignore[arg-type]


def contact_window(sim: asm_rs.Simulation, step: float) -> tuple[float, float]:
    """The strains at the start of the first step and at the end of the last one in which
    the pair carries force, sampled at every ``step``."""
    first = last = math.nan
    while sim.strain < G_OPEN + 0.1:
        s0 = sim.strain
        sim.run(step)
        if len(sim.forces) and sim.forces[0] > 0:
            first = s0 if math.isnan(first) else first
            last = sim.strain
    return first, last


def order(h: list[float], err: list[float]) -> float:
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


def test_steps_converge_on_the_free_pair_at_first_order() -> None:
    """The contact window, located on the step grid, is within two steps of the closed
    form; the pair's separation after it converges to the exact engine's at first order."""
    exact = free_pair(accuracy="exact").run(G_OPEN + 0.2)
    steps = [1e-3, 1e-4, 1e-5]
    err = []
    for h in steps:
        sim = free_pair(integrator="steps", accuracy={"step": h})
        first, last = contact_window(sim, h)
        assert abs(first - G_COLL) <= 2 * h and abs(last - G_OPEN) <= 2 * h, (first, last)
        err.append(distance(sim.run_to(G_OPEN + 0.2), exact))
    assert err[-1] < 1e-4, err
    assert 0.9 < order(steps, err) < 1.1, err


@pytest.fixture(scope="module")
def dense() -> dict[str, object]:
    """A small 2D state at p = 10 after 0.05 strain, and the exact run over 0.005 from it."""
    sim = asm_rs.Simulation.prepare(dim=2, n=32, pressure=10.0, seed=3, equilibration_strain=0.05)
    st = dict(positions=sim.positions, radii=sim.radii, box_length=sim.box_length,
              lees_edwards_offset=sim.lees_edwards_offset, ensemble="pressure", pressure=10.0)
    ex = asm_rs.Simulation.from_state(**st, accuracy="exact").run(0.005)  # type: ignore[arg-type]
    assert ex.stats()["collisions"] >= 1
    return dict(state=st, exact=ex)


def distance(a: asm_rs.Simulation, b: asm_rs.Simulation) -> float:
    L = b.box_length
    x = a.positions - b.positions
    return float(np.abs(x - L * np.round(x / L)).max())


def test_fixed_steps_by_pcg_take_the_steps_of_a_direct_solver() -> None:
    """Under fixed steps pcg iterates only on a factor of the step's own positions, bordered
    for the contacts its LCP's rounds change: the same steps as reuse's direct solves (2D
    N = 256, p = 100, 30 steps: positions within 1e-9), with CG iterations in place of most
    factorisations."""
    sim = asm_rs.Simulation.prepare(dim=2, n=256, pressure=100.0, seed=1, equilibration_strain=0.01)
    st = dict(positions=sim.positions, radii=sim.radii, box_length=sim.box_length,
              lees_edwards_offset=sim.lees_edwards_offset, ensemble="pressure", pressure=100.0)
    runs = {solver: asm_rs.Simulation.from_state(**st, integrator="steps", accuracy={"step": 1e-4, "solver": solver}).run(30e-4)  # type: ignore[arg-type]
            for solver in ("reuse", "pcg")}
    assert distance(runs["pcg"], runs["reuse"]) < 1e-9
    work = {k: v.stats() for k, v in runs.items()}
    assert work["pcg"]["steps"] == work["reuse"]["steps"] == 30
    assert work["pcg"]["pcg_iterations"] > 30 and work["reuse"]["pcg_iterations"] == 0
    assert work["pcg"]["numeric_factorizations"] < 0.6 * work["reuse"]["numeric_factorizations"], work


def test_steps_converge_on_a_small_state_at_first_order(dense: dict[str, object]) -> None:
    st, ex = dense["state"], dense["exact"]
    steps = [1e-4, 1e-5, 1e-6]
    err = [distance(asm_rs.Simulation.from_state(**st, integrator="steps", accuracy={"step": h}).run(0.005), ex)  # type: ignore[arg-type]
           for h in steps]
    assert err[-1] < 1e-7, err
    assert 0.9 < order(steps, err) < 1.1, err


def test_soft_converges_to_hard_as_the_stiffness_grows(dense: dict[str, object]) -> None:
    st, ex = dense["state"], dense["exact"]
    ks = [1e3, 1e4, 1e5]
    err = [distance(asm_rs.Simulation.from_state(**st, model="soft", stiffness=k, max_compression_rate=10.0).run(0.005), ex)  # type: ignore[arg-type]
           for k in ks]
    assert err[-1] < 3e-3, err
    assert 0.8 < -order(ks, err) < 1.2, err


def test_soft_pair_force_approaches_the_hard_one() -> None:
    """The rotating pair of tests/test_analytic.py: a hard contact carries f = −cos θ sin θ / 2;
    the soft pair's force k·δ approaches it as 1/k, with overlap f/k."""
    th0 = 2.4
    c = np.array([5.0, 5.0])
    n = np.array([math.cos(th0), math.sin(th0)])
    pos = np.array([c - 0.5 * n, c + 0.5 * n])
    err = []
    ks = [1e3, 1e4, 1e5]
    for k in ks:
        s = asm_rs.Simulation.from_state(pos, np.array([0.5, 0.5]), 10.0, model="soft", stiffness=k).run(0.3)
        d = s.positions[1] - s.positions[0]
        th = math.atan2(d[1], d[0])
        f_hard = -math.cos(th) * math.sin(th) / 2
        assert s.forces[0] == pytest.approx(-k * s.contact_gaps[0], rel=1e-12)
        err.append(abs(s.forces[0] - f_hard) / f_hard)
    assert err[-1] < 1e-3, err
    assert 0.8 < -order(ks, err) < 1.2, err


def pairs_within(pos: np.ndarray, radii: np.ndarray, L: float, off: float, cut: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (i < k) with its minimum Lees–Edwards image separation, within ``cut``."""
    i, k = np.triu_indices(len(pos), 1)
    d = pos[k] - pos[i]
    shift = np.round(d[:, 1] / L)
    d[:, 0] -= shift * off
    d[:, 1] -= shift * L
    d[:, 0] -= L * np.round(d[:, 0] / L)
    r = np.linalg.norm(d, axis=1)
    keep = r - radii[i] - radii[k] < cut
    return i[keep], k[keep], d[keep]


@pytest.mark.parametrize("solver", ["pcg", "reuse"])
@pytest.mark.parametrize("ensemble", ["volume", "pressure"])
def test_each_fixed_step_solves_its_lcp(dense: dict[str, object], ensemble: str, solver: str) -> None:
    """Over one step dγ from a dense state, recomputed here with numpy from the positions
    before it: f ≥ 0; every pair's linearised end-of-step gap h + dγ (S V) is ≥ 0, and 0
    where f > 0; the particles moved by dγ (V^f + Sᵀf); power balance with the step's gap
    term, |V_na|² = −Σ f (γ + κ r + h/dγ); no overlap, and gaps left open of O(dγ²)."""
    st = dict(dense["state"])  # type: ignore[call-overload]
    if ensemble == "volume":
        st.pop("pressure")
    st["ensemble"] = ensemble
    h = 1e-4
    # pcg: CG on the last factor of the step's positions, bordered; reuse: a factor a solve
    sim = asm_rs.Simulation.from_state(**st, integrator="steps", accuracy={"step": h, "solver": solver})
    sim.run(0.003)  # some steps in: a warm start that is not the exact state
    for _ in range(5):
        x0, L0, off0 = sim.positions.copy(), sim.box_length, sim.lees_edwards_offset
        sim.run(h)
        kappa = sim.dilation_rate
        i, k, d = pairs_within(x0, sim.radii, L0, off0, 0.3)
        r = np.linalg.norm(d, axis=1)
        nrm = d / r[:, None]
        gap = r - sim.radii[i] - sim.radii[k]
        held = {(int(a), int(b)): f for (a, b), f in zip(sim.contacts, sim.forces)}
        f = np.array([held.get((int(a), int(b)), 0.0) for a, b in zip(i, k)])
        assert len(held) == int((f > 0).sum()) and (f >= 0).all()
        vna = np.zeros_like(x0)
        np.add.at(vna, k, nrm * f[:, None])
        np.add.at(vna, i, -nrm * f[:, None])
        gamma = d[:, 0] * d[:, 1] / r
        rate = gamma + kappa * r + np.einsum("cd,cd->c", nrm, vna[k] - vna[i])
        end = gap + h * rate
        scale = h * np.abs(gamma).max()
        assert end.min() > -1e-9 * scale
        assert np.abs(end[f > 0]).max() < 1e-9 * scale
        assert np.sum(vna**2) == pytest.approx(-np.sum(f * (gamma + kappa * r + gap / h)), rel=1e-9)
        # the motion: V = V^f + V_na at the start, and the box by κ
        vf = np.column_stack([x0[:, 1], np.zeros(len(x0))]) + kappa * x0
        moved = x0 + h * (vf + vna)
        L1 = L0 * (1 + kappa * h)
        assert sim.box_length == pytest.approx(L1, rel=1e-14)
        assert sim.lees_edwards_offset == pytest.approx((off0 + h * (L0 + kappa * off0)) % L1, rel=1e-12)
        dx = sim.positions - moved
        shift = np.round(dx[:, 1] / L1)
        dx[:, 0] -= shift * sim.lees_edwards_offset
        dx[:, 1] -= shift * L1
        dx[:, 0] -= L1 * np.round(dx[:, 0] / L1)
        assert np.abs(dx).max() < 1e-11
        # |d + dγ Δv| ≥ n·(d + dγ Δv): the true gap is never below the linearised one, so a
        # fixed step leaves no overlap; its error is the gap it leaves open, O(dγ² |Δv|²)
        assert sim.max_overlap < 1e-14
        dv = np.linalg.norm(vna[k] - vna[i] + vf[k] - vf[i], axis=1)
        assert sim.contact_gaps.max() <= (h * dv.max()) ** 2 / r.min()


def test_soft_pressure_holds_its_target(dense: dict[str, object]) -> None:
    st = dense["state"]
    sim = asm_rs.Simulation.from_state(**st, model="soft", stiffness=1e4, max_compression_rate=10.0)  # type: ignore[arg-type]
    for _ in range(5):
        sim.run(0.002)
        assert sim.pressure == pytest.approx(10.0, rel=1e-3)
        assert np.allclose(sim.forces, -1e4 * sim.contact_gaps, rtol=1e-12, atol=0)
        assert sim.max_overlap > 0 and np.isfinite(sim.nonaffine_velocities).all()


@pytest.mark.parametrize("kw", [dict(integrator="steps", accuracy={"step": 1e-4}),
                                dict(model="soft", stiffness=1e4, max_compression_rate=10.0)])
def test_cheaper_methods_resume_bit_for_bit(dense: dict[str, object], kw: dict[str, object]) -> None:
    a = asm_rs.Simulation.from_state(**dense["state"], **kw).run(0.002).canonicalize()  # type: ignore[arg-type]
    b = asm_rs.Simulation.restore(a.save_state())
    assert (b.model, b.integrator) == (a.model, a.integrator)
    a.run(0.002)
    b.run(0.002)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.forces, b.forces)


def test_to_exact_hands_over_to_an_exact_state(dense: dict[str, object]) -> None:
    for kw in (dict(integrator="steps", accuracy={"step": 1e-4}), dict(model="soft", stiffness=1e4, max_compression_rate=10.0)):
        sim = asm_rs.Simulation.from_state(**dense["state"], **kw).run(0.003)  # type: ignore[arg-type]
        sim.to_exact()
        assert sim.exact_events and sim.model == "hard" and sim.integrator == "events"
        assert sim.max_overlap < 1e-12 and (sim.forces > 0).all()
        assert sim.pressure == pytest.approx(10.0, rel=1e-9)
        sim.run(0.002)
        assert sim.stats()["collisions"] >= 0 and len(sim.events()) == sim.n_events


@pytest.mark.parametrize("kw, field", [
    (dict(integrator="steps", accuracy={"step": 0.0}), "step"),
    (dict(integrator="steps", accuracy={"step": math.inf}), "step"),
    (dict(integrator="steps", accuracy={"step": -1e-3}), "step"),
    (dict(integrator="leapfrog"), "integrator"),
    (dict(model="soft"), "stiffness"),
    (dict(model="soft", stiffness=0.0), "stiffness"),
    (dict(model="soft", stiffness=-1.0), "stiffness"),
    (dict(model="soft", stiffness=math.nan), "stiffness"),
    (dict(model="hard", stiffness=1e4), "stiffness"),
    (dict(model="sticky"), "model"),
])
def test_bad_method_input_is_refused(kw: dict[str, object], field: str) -> None:
    with pytest.raises(InputError, match=f"invalid {field}"):
        free_pair(**kw)


def test_per_collision_observables_need_exact_events() -> None:
    for kw in (dict(integrator="steps"), dict(model="soft", stiffness=1e4)):
        sim = free_pair(**kw)
        assert not sim.exact_events
        with pytest.raises(InputError, match="invalid observe"):
            sim.set_observe(response_every=1)
        sim.set_observe(response_every=0)
    base = {"ensemble": {"pressure": 100.0}, "observables": {"collisions": {}, "timeseries": {}}}
    with pytest.raises(InputError, match="invalid scene.observables.collisions with integrator"):
        asm_rs.Scene.from_dict({**base, "accuracy": {"integrator": "steps"}})
    with pytest.raises(InputError, match="invalid scene.observables.collisions with model"):
        asm_rs.Scene.from_dict({**base, "system": {"model": "soft", "stiffness": 1e4}})
    with pytest.raises(InputError, match="invalid scene.system.stiffness"):
        asm_rs.Scene.from_dict({"ensemble": {"pressure": 100.0}, "system": {"model": "soft"}})
    ok = asm_rs.Scene.from_dict({"ensemble": {"pressure": 100.0}, "accuracy": {"integrator": "steps"},
                                 "observables": {"timeseries": {}, "snapshots": {}}})
    assert not ok.exact_events


SCENE = {"system": {"n": 64, "seed": 2}, "ensemble": {"pressure": 100.0, "max_compression_rate": 10.0},
         "prepare": {"equilibration_strain": 0.02}, "run": {"strain": 0.02, "chunk": 0.005},
         "observables": {"timeseries": {"interval": 0.005}, "snapshots": {"interval": 0.01}}}


@pytest.mark.parametrize("method", [{"accuracy": {"integrator": "steps", "step": 1e-4}},
                                    {"system": {"n": 64, "seed": 2, "model": "soft", "stiffness": 1e4}}])
def test_scenes_run_by_the_cheaper_methods(tmp_path: object, method: dict) -> None:
    import polars as pl

    out = asm_rs.run_scene(asm_rs.Scene.from_dict({**SCENE, **method}), tmp_path / "run")  # type: ignore[operator]
    ts = pl.read_parquet(out / "timeseries")
    assert len(ts) == 5 and ts["pressure"].is_finite().all()
    assert ts["pressure"].to_numpy() == pytest.approx(100.0, rel=1e-3)
    soft = "system" in method
    assert (ts["max_overlap"] > 1e-3).all() if soft else (ts["max_overlap"] < 1e-14).all()
    assert ts["n_events"].max() == 0
    assert len(pl.read_parquet(out / "snapshots")) == 3 * 64


def test_equilibration_by_steps_hands_over_to_exact_events(tmp_path: object) -> None:
    import polars as pl

    scene = asm_rs.Scene.from_dict({**SCENE, "prepare": {"equilibration_strain": 0.02, "equilibration_integrator": "steps"},
                                    "observables": {"collisions": {}, "timeseries": {"interval": 0.005}}})
    out = asm_rs.run_scene(scene, tmp_path / "run")  # type: ignore[operator]
    coll = pl.read_parquet(out / "collisions")
    assert len(coll) > 0 and coll["omega_c"].is_finite().all()
    ts = pl.read_parquet(out / "timeseries")
    assert (ts["max_overlap"] < 1e-12).all() and (ts["max_contact_gap"] < 1e-12).all()
    # the exact events solve with the scene's policy (unset: pcg), not with a direct one of the steps
    from asm_rs.runner import _load_checkpoint
    sim, _ = _load_checkpoint(out)
    assert sim.accuracy["solver"] == "pcg" and sim.accuracy["integrator"] == "events"
    steps = asm_rs.Simulation.from_state([[0.0, 0.0], [1.0, 0.0]], [0.5, 0.5], 8.0, integrator="steps", solver="reuse")
    assert steps.accuracy["solver"] == "reuse"
    assert steps.to_exact("refactor").accuracy["solver"] == "refactor" and steps.to_exact().accuracy["solver"] == "pcg"
    with pytest.raises(asm_rs.InputError, match='invalid solver = "lu": allowed is "refactor", "reuse" or "pcg"'):
        steps.to_exact("lu")  # type: ignore[arg-type]
