"""Bad input raises asm_rs.InputError (an AsmError and a ValueError) naming the field."""

import sys

import numpy as np
import pytest

import asm_rs

L = 10.0
GOOD_R = np.array([[2.0, 2.0], [5.0, 5.0], [8.0, 3.0]])
GOOD_A = np.full(3, 0.5)


def test_exception_hierarchy():
    assert issubclass(asm_rs.InputError, asm_rs.AsmError)
    assert issubclass(asm_rs.InputError, ValueError)
    assert issubclass(asm_rs.AsmError, Exception)


def test_good_input_is_accepted():
    sim = asm_rs.Simulation.from_state(GOOD_R, GOOD_A, L)
    assert sim.n == 3 and sim.dim == 2


def raises_naming(field, fn, *args, **kwargs):
    with pytest.raises(asm_rs.InputError) as info:
        fn(*args, **kwargs)
    assert field in str(info.value), f"message {str(info.value)!r} does not name {field!r}"


def test_overlapping_particles():
    R = GOOD_R.copy()
    R[1] = R[0] + [0.9, 0.0]
    raises_naming("positions", asm_rs.Simulation.from_state, R, GOOD_A, L)


def test_overlap_through_lees_edwards_image():
    # (2, 9.8) and (8.3, 0.3) are far apart inside the box, but with δx = 3.7
    # k's image one box up sits at (12.0, 10.3) ≡ (2.0, 10.3): 0.5 above i,
    # an overlap of half a diameter.
    R = np.array([[2.0, 9.8], [8.3, 0.3]])
    raises_naming("positions", asm_rs.Simulation.from_state, R, np.full(2, 0.5), L,
                  lees_edwards_offset=3.7)
    # Without the offset the same positions are fine.
    asm_rs.Simulation.from_state(R, np.full(2, 0.5), L)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_position(bad):
    R = GOOD_R.copy()
    R[2, 1] = bad
    raises_naming("positions", asm_rs.Simulation.from_state, R, GOOD_A, L)


@pytest.mark.parametrize("bad", [-0.5, 0.0, np.nan])
def test_bad_radius(bad):
    a = GOOD_A.copy()
    a[1] = bad
    raises_naming("radii", asm_rs.Simulation.from_state, GOOD_R, a, L)


def test_radii_length_mismatch():
    raises_naming("radii", asm_rs.Simulation.from_state, GOOD_R, np.full(4, 0.5), L)


@pytest.mark.parametrize("shape", [(3, 4), (3, 1), (6,)])
def test_wrong_position_shape(shape):
    R = np.full(shape, 1.0) + np.arange(np.prod(shape)).reshape(shape) * 2.0
    raises_naming("positions", asm_rs.Simulation.from_state, R, GOOD_A, L)


@pytest.mark.parametrize("bad", [0.0, -10.0, np.nan, 1e154])
def test_bad_box_length(bad):
    raises_naming("box_length", asm_rs.Simulation.from_state, GOOD_R, GOOD_A, bad)


def test_pressure_ensemble_requires_pressure():
    raises_naming("pressure", asm_rs.Simulation.from_state, GOOD_R, GOOD_A, L, ensemble="pressure")


def test_unknown_ensemble():
    raises_naming("ensemble", asm_rs.Simulation.from_state, GOOD_R, GOOD_A, L, ensemble="npt")


def test_prepare_needs_exactly_one_of_pressure_and_phi():
    with pytest.raises(asm_rs.InputError) as info:
        asm_rs.Simulation.prepare(dim=2, n=16, pressure=10.0, phi=0.8, seed=0)
    msg = str(info.value)
    assert "pressure" in msg or "phi" in msg
    with pytest.raises(asm_rs.InputError) as info:
        asm_rs.Simulation.prepare(dim=2, n=16, seed=0)
    msg = str(info.value)
    assert "pressure" in msg or "phi" in msg


def test_prepare_bad_dim():
    raises_naming("dim", asm_rs.Simulation.prepare, dim=4, n=16, pressure=10.0, seed=0)


def test_unreachable_packing_fraction():
    with pytest.raises(asm_rs.UnreachableError) as info:
        asm_rs.Simulation.prepare(dim=2, n=32, phi=0.95, seed=0, equilibration_strain=0.0)
    assert "phi = 0.95" in str(info.value) and "allowed" in str(info.value)


@pytest.mark.parametrize("bad", [np.array([["a", "b"]] * 3), GOOD_R.astype(complex), GOOD_R.astype(object)])
def test_positions_of_a_wrong_dtype(bad):
    raises_naming("positions", asm_rs.Simulation.from_state, bad, GOOD_A, L)


@pytest.mark.parametrize("acc, field", [({"max_step": "small"}, "max_step"), ({"solver": 3}, "solver"),
                                        ({1: 0.1}, "accuracy"), ({"max_step": -1.0}, "max_step"),
                                        ({"trajectory_tol": 0.5}, "trajectory_tol"), ({"trajectory_tol": 0.0}, "trajectory_tol")])
def test_accuracy_values_of_a_wrong_type(acc, field):
    raises_naming(field, asm_rs.Simulation.from_state, GOOD_R, GOOD_A, L, accuracy=acc)


def test_prepare_bad_start():
    raises_naming("start", asm_rs.Simulation.prepare, dim=2, n=16, pressure=10.0, seed=0, start="jammed")


def test_missing_optional_dependency_names_the_fix(monkeypatch):
    """Without matplotlib the figures raise MissingDependencyError (a ModuleNotFoundError),
    naming the package and the install command, not an InputError."""
    import polars as pl

    from asm_rs import figures

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(asm_rs.MissingDependencyError, match=r"matplotlib.*pip install -e \.\[plot\]") as e:
        figures.collision_snapshot(pl.DataFrame(), pl.DataFrame(), "x.png")
    assert isinstance(e.value, ModuleNotFoundError) and e.value.name == "matplotlib"


def test_small_things_a_user_reads():
    """Messages in Python terms, and no silent no-ops."""
    with pytest.raises(asm_rs.InputError, match=r"pressure/phi = 100.0/0.8: allowed is exactly one") as e:
        asm_rs.Simulation.prepare(dim=2, n=16, pressure=100.0, phi=0.8, seed=0)
    assert "Some(" not in str(e.value)
    sim = asm_rs.Simulation.prepare(dim=2, n=16, pressure=10.0, seed=0, equilibration_strain=0.01)
    sim.run(0.01)
    with pytest.raises(asm_rs.InputError, match="below the current strain"):
        sim.run_to(0.005)
    assert "annotations" not in dir(asm_rs)
    assert "p=-0" not in repr(asm_rs.Simulation.from_state([[1.0, 1.0], [3.0, 3.0]], [0.5, 0.5], 10.0))


def test_jam_at_constant_volume_says_what_happened():
    """A constant-volume state near jamming that the shear jams: the error says so, with the
    packing fraction and the last pressure, and names the ways on."""
    sim = asm_rs.Simulation.prepare(dim=2, n=16, phi=0.828, seed=1, equilibration_strain=0.0)
    with pytest.raises(asm_rs.NumericalError, match=r"jammed at constant volume \(phi 0\.828000, last pressure .*constant pressure.*lower phi"):
        sim.run(0.1)
