"""Scenes: TOML and Python objects, validated on load with errors that name the field."""

import pytest

import asm_rs
from asm_rs import scene as S

GOOD = """
[system]
dim = 3
n = 128
sizes = "monodisperse"
seed = 7

[ensemble]
kind = "volume"
phi = 0.55

[run]
strain = 0.5

[accuracy]
max_step = 0.01

[observables.collisions]
every = 2
pre_state = true

[observables.timeseries]
interval = 0.05
"""


def test_toml_loads_and_round_trips():
    sc = S.Scene.from_toml(GOOD)
    assert sc.system == S.System(dim=3, n=128, sizes="monodisperse", seed=7)
    assert sc.ensemble.kind == "volume" and sc.ensemble.phi == 0.55 and sc.ensemble.pressure is None
    assert sc.accuracy.max_step == 0.01 and sc.accuracy.event_tol == 1e-10
    assert sc.observables.collisions == S.Collisions(every=2, response=True, pre_state=True)
    assert sc.observables.openings is None and sc.observables.snapshots is None
    assert S.Scene.from_toml(sc.to_toml()) == sc
    assert S.Scene.from_dict(sc.to_dict()) == sc


def test_defaults_are_a_valid_scene_and_python_objects_match_toml():
    assert S.Scene().ensemble.pressure == 100.0
    sc = S.Scene(
        system=S.System(dim=3, n=128, sizes="monodisperse", seed=7),
        ensemble=S.EnsembleSpec(kind="volume", phi=0.55),
        run=S.RunSpec(strain=0.5),
        accuracy=S.AccuracySpec(max_step=0.01),
        observables=S.Observables(collisions=S.Collisions(every=2, pre_state=True), timeseries=S.TimeSeries(0.05)),
    )
    assert sc == S.Scene.from_toml(GOOD)
    assert sc.with_changes(run={"strain": 2.0}).run.strain == 2.0


def test_load_from_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(GOOD)
    assert S.Scene.load(p) == S.Scene.from_toml(GOOD)
    with pytest.raises(asm_rs.InputError, match="scene path"):
        S.Scene.load(tmp_path / "missing.toml")


BAD = [
    ({"sytem": {}}, "scene.sytem", "unknown field"),
    ({"system": {"nn": 3}}, "scene.system.nn", "allowed are dim, n, sizes"),
    ({"system": {"n": 1}}, "scene.system.n = 1", "integer >= 2"),
    ({"system": {"n": 2.5}}, "scene.system.n = 2.5", "integer >= 2"),
    ({"system": {"n": True}}, "scene.system.n = True", "integer"),
    ({"system": {"dim": 4}}, "scene.system.dim = 4", "2 or 3"),
    ({"system": {"dim": 2.0}}, "scene.system.dim = 2.0", "2 or 3"),
    ({"system": {"sizes": "tri"}}, "scene.system.sizes = 'tri'", '"bidisperse"'),
    ({"system": {"size_ratio": 0.5}}, "scene.system.size_ratio = 0.5", ">= 1"),
    ({"system": {"seed": -1}}, "scene.system.seed = -1", "2\\*\\*64"),
    ({"ensemble": {"pressure": -3.0}}, "scene.ensemble.pressure = -3.0", "> 0"),
    ({"ensemble": {"pressure": float("nan")}}, "scene.ensemble.pressure = nan", "finite"),
    ({"ensemble": {"kind": "volume"}}, "scene.ensemble", "a phi and no pressure"),
    ({"ensemble": {"kind": "volume", "phi": 1.2}}, "scene.ensemble.phi = 1.2", "\\(0, 1\\)"),
    ({"ensemble": {"kind": "npt", "pressure": 1.0}}, "scene.ensemble.kind = 'npt'", '"pressure" or "volume"'),
    ({"run": {"strain": "long"}}, "scene.run.strain = 'long'", "finite number > 0"),
    ({"run": {"chunk": 0.0}}, "scene.run.chunk = 0.0", "> 0"),
    ({"accuracy": {"event_tol": 0.1}}, "scene.accuracy.event_tol = 0.1", "1e-3"),
    ({"accuracy": {"projection_tol": 1e-9}}, "scene.accuracy.projection_tol", "event_tol"),
    ({"accuracy": {"tolerance": 1.0}}, "scene.accuracy.tolerance", "unknown field"),
    ({"accuracy": {"solver": "lu"}}, "scene.accuracy.solver = 'lu'", '"refactor" or "reuse" or "pcg"'),
    ({"accuracy": {"solver_tol": 1e-3}}, "scene.accuracy.solver_tol = 0.001", "1e-16, 1e-6"),
    ({"accuracy": {"trajectory_tol": 1.0}}, "scene.accuracy.trajectory_tol = 1.0", "a number in"),
    ({"accuracy": "sloppy"}, "scene.accuracy = 'sloppy'", '"exact", "balanced", "fast"'),
    ({"observables": {"colisions": {}}}, "scene.observables.colisions", "allowed are collisions"),
    ({"observables": {"collisions": {"every": 0}}}, "scene.observables.collisions.every = 0", ">= 1"),
    ({"observables": {"collisions": {"pre_state": 1}}}, "scene.observables.collisions.pre_state = 1", "true or false"),
    ({"observables": {"timeseries": 5}}, "scene.observables.timeseries = 5", "table"),
    ({"run": 3}, "scene.run = 3", "table"),
]


@pytest.mark.parametrize("data, field, allowed", BAD, ids=[b[1] for b in BAD])
def test_bad_scenes_name_field_value_and_allowed(data, field, allowed):
    with pytest.raises(asm_rs.InputError, match=allowed) as e:
        S.Scene.from_dict(data)
    assert str(e.value).startswith(f"invalid {field}"), str(e.value)


def test_bad_python_objects_are_rejected_too():
    with pytest.raises(asm_rs.InputError, match="scene.system.n = 0"):
        S.Scene(system=S.System(n=0))
    with pytest.raises(asm_rs.InputError, match="scene.run.strain = -1"):
        S.Scene(run=S.RunSpec(strain=-1))


def test_accuracy_presets_and_solver():
    fast = S.Scene.from_toml('accuracy = "fast"\n').accuracy
    assert fast == S.AccuracySpec(**asm_rs.accuracy_preset("fast"))
    assert fast.event_tol > S.AccuracySpec().event_tol
    assert S.Scene.from_toml('[accuracy]\nsolver = "refactor"\n').accuracy.solver == "refactor"
    # an unset solver is "pcg", as the preset says, for exact events and fixed steps alike
    assert S.AccuracySpec() == S.AccuracySpec(**{**asm_rs.accuracy_preset("balanced"), "solver": None})
    steps = asm_rs.Simulation.from_state([[0.0, 0.0], [3.0, 0.0]], [0.5, 0.5], 8.0, integrator="steps")
    assert steps.accuracy["solver"] == "pcg"
    sim = asm_rs.Simulation.from_state([[0.0, 0.0], [3.0, 0.0]], [0.5, 0.5], 8.0, accuracy="exact", solver="reuse")
    assert sim.accuracy["solver"] == "reuse" and sim.accuracy["event_tol"] == 1e-12
    with pytest.raises(asm_rs.InputError, match="solver"):
        asm_rs.Simulation.from_state([[0.0, 0.0], [3.0, 0.0]], [0.5, 0.5], 8.0, solver="lu")  # type: ignore[arg-type]


def test_toml_syntax_error_is_an_input_error():
    with pytest.raises(asm_rs.InputError, match="does not parse"):
        S.Scene.from_toml("[system\nn = 3")


def test_example_scenes_load():
    from pathlib import Path

    files = sorted((Path(__file__).parent.parent / "examples" / "scenes").glob("*.toml"))
    assert len(files) >= 6
    for f in files:
        sc = S.Scene.load(f)
        assert S.Scene.from_toml(sc.to_toml()) == sc
    seed = [S.Scene.load(f) for f in files if f.name.startswith("seed_3d")]
    assert sorted(s.ensemble.pressure for s in seed) == [10.0, 30.0, 100.0, 300.0, 1000.0]
    assert all(s.system.dim == 3 and s.system.n == 2000 for s in seed)
