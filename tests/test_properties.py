"""Property-based tests (hypothesis): the model's invariants on random valid configurations,
and fuzzing of the two doors into the engine, ``Simulation.from_state`` and the scene loader.

Invariants (``checks.assert_physical`` on every sampled state): f ≥ 0, complementarity, no
overlap, power balance, and velocities that are the QP's unique solution even where the
forces are not (certified by its KKT conditions, and against the dense NNLS where that can
solve the state). The examples are derandomized so that CI runs the same ones every time;
``ASM_RS_HYPOTHESIS=random`` draws new ones and ``ASM_RS_HYPOTHESIS_SCALE=10`` ten times as
many.
"""

from __future__ import annotations

import math
import os
import string

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import asm_rs
import dense
from asm_rs import scene as S
from checks import assert_events_finite, assert_physical

RANDOM = os.environ.get("ASM_RS_HYPOTHESIS") == "random"
SCALE = int(os.environ.get("ASM_RS_HYPOTHESIS_SCALE", "1"))


def props(n: int) -> settings:
    return settings(max_examples=n * SCALE, deadline=None, derandomize=not RANDOM, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------
# invariants on random valid configurations
# --------------------------------------------------------------------------


@props(25)
@given(
    dim=st.sampled_from([2, 3]),
    n=st.integers(16, 48),
    seed=st.integers(0, 2**32),
    log_p=st.floats(0.0, 3.5),
    sizes=st.sampled_from(["bidisperse", "monodisperse", "polydisperse"]),
    strain=st.floats(1e-4, 0.02),
)
def test_random_packings_solve_the_model(dim, n, seed, log_p, sizes, strain):
    n = max(n, 40) if dim == 3 else n  # fewer cannot jam in a box the neighbour search allows
    try:
        sim = asm_rs.Simulation.prepare(dim=dim, n=n, pressure=10**log_p, sizes=sizes, seed=seed,
                                        equilibration_strain=0.005)
    except asm_rs.UnreachableError:
        # a small system whose box reached its smallest side: allowed, and said so
        assert n < 64
        return
    assert_physical(sim)
    sim.run(strain)
    assert_physical(sim)
    assert_events_finite(sim)


def _place(rng, R, L, dim, offset=0.0):
    """Translates a cluster to a random place, often across a face or a corner, and wraps it
    into the box with the Lees–Edwards images of that offset."""
    shift = rng.uniform(0, L, size=dim)
    return dense.wrap_positions(R + shift, L, offset)


@props(100)
@given(
    dim=st.sampled_from([2, 3]),
    n=st.integers(2, 12),
    seed=st.integers(0, 2**32),
    offset=st.floats(0.0, 12.0),
    ensemble=st.sampled_from(["volume", "pressure"]),
)
def test_random_tree_clusters_have_unique_forces(dim, n, seed, offset, ensemble):
    """A tree of touching particles anywhere in a Lees–Edwards box: S has independent rows,
    so the forces are unique and equal the dense reference's as well."""
    rng = np.random.default_rng(seed)
    L = 12.0
    R, a, _ = dense.random_tree_cluster(rng, n, dim)
    R = _place(rng, R, L, dim, offset)
    kw = {"pressure": 1e3} if ensemble == "pressure" else {}
    sim = asm_rs.Simulation.from_state(R, a, L, lees_edwards_offset=offset, ensemble=ensemble, **kw)
    s = assert_physical(sim)
    st_ = dense.solve_state(s["positions"], a, L, s["offset"], kappa=s["kappa"])
    _, fe, fd = dense.aligned_forces(s["contacts"], s["forces"], st_["pairs"], st_["f"])
    assert np.allclose(fe, fd, rtol=0, atol=1e-9 * (np.abs(fd).max(initial=0.0) + 1.0))


def lattice_cluster(rng, dim, n):
    """n sites of a close-packed lattice (triangular in 2D, FCC in 3D), grown as a connected
    blob: touching unit particles with many loops, so N is often singular."""
    if dim == 2:
        basis = np.array([[1.0, 0.0], [0.5, math.sqrt(3) / 2]])
        steps = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, -1), (-1, 1)]
    else:
        basis = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 0.0]]) / math.sqrt(2)
        steps = [s for s in np.ndindex(3, 3, 3) if sum(abs(x - 1) for x in s) in (1, 2)]
        steps = [tuple(x - 1 for x in s) for s in steps]
        steps = [s for s in steps if abs(np.linalg.norm(np.array(s) @ basis) - 1.0) < 1e-12]
    sites = {(0,) * dim}
    while len(sites) < n:
        site = list(sites)[rng.integers(len(sites))]
        step = steps[rng.integers(len(steps))]
        sites.add(tuple(x + y for x, y in zip(site, step)))
    R = np.array(sorted(sites), dtype=np.float64) @ basis
    return R - R.mean(axis=0), np.full(n, 0.5)


@props(100)
@given(
    dim=st.sampled_from([2, 3]),
    n=st.integers(3, 14),
    seed=st.integers(0, 2**32),
    compress=st.booleans(),
    strain=st.floats(0.0, 0.3),
)
def test_lattice_clusters_velocities_unique_where_forces_are_not(dim, n, seed, compress, strain):
    """Crystalline blobs (states of self-stress), sheared, or compressed fast enough that
    every contact is loaded: the state solves the model and the stresses, which a self-stress
    inside the box does not change, equal the dense reference's."""
    rng = np.random.default_rng(seed)
    L = 20.0
    R, a = lattice_cluster(rng, dim, n)
    R = _place(rng, R, L, dim)
    kw = dict(ensemble="pressure", pressure=1e6, max_compression_rate=2.0) if compress else {}
    sim = asm_rs.Simulation.from_state(R, a, L, **kw)
    if strain:
        sim.run(strain)
    s = assert_physical(sim, max_rate=2.0 if compress else 0.1)
    if s["dense_solved"]:
        st_ = dense.solve_state(s["positions"], a, s["box_length"], s["offset"], kappa=s["kappa"])
        # forces are O(|γ|) = O(1) here: an absolute floor for clusters that carry no load
        tol = 1e-9 * (abs(st_["pressure"]) + abs(st_["shear_stress"])) + 1e-15
        assert abs(s["pressure"] - st_["pressure"]) <= tol
        assert abs(s["shear_stress"] - st_["shear_stress"]) <= tol


# --------------------------------------------------------------------------
# fuzzing: every input is either accepted (and then solves the model) or refused with an
# InputError; nothing else escapes
# --------------------------------------------------------------------------

weird_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-20, 20),
    st.sampled_from([0.0, -0.0, 0.5, 1e-300, 1e300]),
)


@st.composite
def from_state_args(draw):
    n = draw(st.integers(0, 6))
    dim = draw(st.sampled_from([1, 2, 3, 4]))
    dtype = draw(st.sampled_from([np.float64, np.float32, np.int64, np.complex128, object, "U3", bool]))
    if draw(st.booleans()):
        shape = (n, dim)
    else:
        shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, max_side=4))
    if dtype in (np.float64, np.float32):
        pos = draw(hnp.arrays(dtype, shape, elements=st.floats(-5, 25, width=32) | weird_floats.filter(lambda x: abs(x) < 3e38 or not math.isfinite(x))))
    elif dtype == np.int64:
        pos = draw(hnp.arrays(dtype, shape, elements=st.integers(-5, 25)))
    elif dtype is object:
        pos = np.empty(shape, dtype=object)
        pos.fill(draw(st.one_of(st.none(), st.text(max_size=2), st.floats())))
    else:
        pos = np.zeros(shape, dtype=dtype)
    rn = draw(st.sampled_from([n, n + 1, max(n - 1, 0)]))
    radii = draw(hnp.arrays(np.float64, (rn,), elements=st.floats(0.2, 0.7) | weird_floats))
    box = draw(st.floats(0.0, 40.0) | weird_floats)
    offset = draw(st.floats(-30, 30) | weird_floats)
    ensemble = draw(st.sampled_from(["volume", "pressure", "npt", ""]))
    pressure = draw(st.one_of(st.none(), weird_floats, st.floats(0.1, 100)))
    accuracy = draw(st.one_of(st.none(), st.sampled_from(["fast", "exact", "sloppy"]),
                              st.dictionaries(st.sampled_from(["max_step", "event_tol", "skin", "solver", "nope"]),
                                              st.one_of(weird_floats, st.text(max_size=6)), max_size=2)))
    return pos, radii, box, offset, ensemble, pressure, accuracy


@props(1000)
@given(from_state_args())
def test_fuzz_from_state(args):
    pos, radii, box, offset, ensemble, pressure, accuracy = args
    try:
        sim = asm_rs.Simulation.from_state(pos, radii, box, lees_edwards_offset=offset, ensemble=ensemble,
                                           pressure=pressure, accuracy=accuracy)
    except asm_rs.InputError as e:
        msg = str(e)
        assert "allowed" in msg or "overlap" in msg, msg
        return
    assert_physical(sim)


def _scalar():
    return st.one_of(st.none(), st.booleans(), st.integers(-3, 10**6), weird_floats,
                     st.text(string.ascii_letters + " _.=[]\"'", max_size=8))


DEFAULT = S.Scene().to_dict()


@st.composite
def mutated_scene(draw):
    """The default scene with a few fields removed, replaced by junk or added."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in DEFAULT.items()}
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from(sorted(data) + ["junk"]))
        action = draw(st.sampled_from(["drop", "set", "add", "replace_section"]))
        if action == "replace_section":
            data[section] = draw(_scalar())
        elif section in data and isinstance(data[section], dict) and data[section]:
            key = draw(st.sampled_from(sorted(data[section])))
            if action == "drop":
                del data[section][key]
            elif action == "set":
                data[section][key] = draw(_scalar())
            else:
                data[section][draw(st.text(string.ascii_lowercase + "_", min_size=1, max_size=8))] = draw(_scalar())
        else:
            data[section] = draw(st.dictionaries(st.text(string.ascii_lowercase, min_size=1, max_size=6), _scalar(), max_size=3))
    return data


@props(300)
@given(mutated_scene())
def test_fuzz_scene_from_dict(data):
    try:
        scene = S.Scene.from_dict(data)
    except asm_rs.InputError as e:
        assert "scene" in str(e) and "allowed" in str(e), str(e)
        return
    assert S.Scene.from_toml(scene.to_toml()) == scene


@props(200)
@given(st.text(max_size=200) | st.builds(lambda s: S.Scene().to_toml()[: len(s)] + s,
                                         st.text(string.printable, max_size=40)))
def test_fuzz_scene_from_toml(text):
    try:
        scene = S.Scene.from_toml(text)
    except asm_rs.InputError:
        return
    assert S.Scene.from_toml(scene.to_toml()) == scene
