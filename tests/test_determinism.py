"""Same seed, same bits; different seed, different state."""

import numpy as np
import pytest

import asm_rs
import dense

FIELDS = ("positions", "radii", "box_length", "offset", "contacts", "forces", "velocities", "pressure")


def prepared(dim, seed):
    return asm_rs.Simulation.prepare(dim=dim, n=64, pressure=10.0, seed=seed, equilibration_strain=0.2)


def assert_identical(a, b):
    for key in FIELDS:
        assert np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("dim", [2, 3])
def test_same_seed_is_bit_identical(dim):
    a, b = prepared(dim, 7), prepared(dim, 7)
    assert_identical(dense.snapshot(a), dense.snapshot(b))
    for sim in (a, b):
        sim.run(0.1)
        sim.run(0.1)
    sa, sb = dense.snapshot(a), dense.snapshot(b)
    assert_identical(sa, sb)
    assert a.events().equals(b.events())
    assert a.events().num_rows > 0


@pytest.mark.parametrize("dim", [2, 3])
def test_different_seed_differs(dim):
    a, b = prepared(dim, 7), prepared(dim, 8)
    assert not np.array_equal(a.positions, b.positions)
    a.run(0.1)
    b.run(0.1)
    assert not np.array_equal(a.positions, b.positions)


def test_from_state_runs_are_bit_identical():
    # A small cluster with contacts and a collision to come.
    rng = np.random.default_rng(3)
    R, a, _ = dense.random_tree_cluster(rng, 6, 2, centre=[5.0, 5.0])
    R = np.vstack([R, [[1.0, 7.5]], [[3.5, 9.0]]])
    a = np.concatenate([a, [0.5, 0.5]])
    sims = [asm_rs.Simulation.from_state(R, a, 10.0, lees_edwards_offset=1.3) for _ in range(2)]
    for s in sims:
        s.run(1.5)
    assert_identical(dense.snapshot(sims[0]), dense.snapshot(sims[1]))
    assert sims[0].events().equals(sims[1].events())
