"""Scenes: one declarative description of a run, as a TOML file or the equivalent Python object.

A scene names the system, the ensemble and its target, the preparation, the run length, the
accuracy knobs and the observables to record with their sampling. It is validated on load:
an unknown field, a wrong type or an out-of-range value raises :class:`~asm_rs.InputError`
naming the field (as a dotted path), the value and what is allowed.

    [system]
    dim = 2
    n = 256
    sizes = "bidisperse"
    size_ratio = 1.4
    seed = 1

    [ensemble]
    kind = "pressure"
    pressure = 100.0

    [run]
    strain = 1.0

    [observables.collisions]
    every = 1
    pre_state = true
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from .errors import InputError

__all__ = [
    "Scene",
    "System",
    "EnsembleSpec",
    "Prepare",
    "RunSpec",
    "AccuracySpec",
    "Observables",
    "Collisions",
    "Openings",
    "TimeSeries",
    "Snapshots",
    "ResponseFields",
    "VelocityCorrelation",
]


def _positive(x: float) -> bool:
    return x > 0


def _nonneg(x: float) -> bool:
    return x >= 0


@dataclass(frozen=True)
class System:
    """The particles."""

    dim: Literal[2, 3] = 2
    n: int = 256
    sizes: Literal["monodisperse", "bidisperse", "polydisperse"] = "bidisperse"
    #: diameter ratio large/small (bidisperse) or largest/smallest (polydisperse)
    size_ratio: float = 1.4
    seed: int = 1
    #: exact hard contacts, or harmonic soft ones (force ``stiffness`` × overlap)
    model: Literal["hard", "soft"] = "hard"
    stiffness: float | None = None

    _checks = {
        "n": (lambda v: v >= 2, "an integer >= 2"),
        "stiffness": (_positive, "a finite number > 0"),
        "size_ratio": (lambda v: v >= 1, "a number >= 1"),
        "seed": (lambda v: 0 <= v < 2**64, "an integer in [0, 2**64)"),
    }


@dataclass(frozen=True)
class EnsembleSpec:
    """Constant pressure at ``pressure``, or constant volume at packing fraction ``phi``
    (reached by compression from the random start)."""

    kind: Literal["pressure", "volume"] = "pressure"
    pressure: float | None = None
    phi: float | None = None
    #: largest compression rate −κ per unit strain while the state is dilute
    max_compression_rate: float = 0.1

    _checks = {
        "pressure": (_positive, "a finite number > 0"),
        "phi": (lambda v: 0 < v < 1, "a number in (0, 1)"),
        "max_compression_rate": (_positive, "a finite number > 0"),
    }


@dataclass(frozen=True)
class Prepare:
    """Preparation from a seeded random start below jamming (see ``Simulation.prepare``)."""

    #: strain sheared at the target before the run starts
    equilibration_strain: float = 1.0
    #: a run folder (relative to this run's folder) whose final state is the start instead of
    #: a random one, brought to this scene's pressure (``Simulation.prepare_from``): a ladder
    #: of pressures near jamming without a compression from random for each
    start_from: str | None = None
    #: then sheared until at least this many more collisions, if set (a correlation time
    #: near jamming is a number of collisions rather than a strain, which goes like 1/p)
    equilibration_collisions: int | None = None
    #: how a pressure target is approached from the random start (``Simulation.prepare``):
    #: compressed under shear from below, or from a soft packing near jamming with its near
    #: contacts closed (3D N = 2000: p = 100 in 220 s instead of 27 min, p = 1000 in 216 s
    #: instead of hours; another state, so the
    #: equilibration approaches the steady state from another side)
    start: Literal["compression", "near_jamming"] = "compression"
    #: the compression and the equilibration by fixed strain steps (``accuracy.step``) of
    #: hard contacts instead of exact events, then the hand-over to exact events (a
    #: projection onto touching and the exact LCP): much cheaper near jamming
    equilibration_integrator: Literal["events", "steps"] = "events"
    #: "fixed": the strain and collisions above; "stationary": after the strain, sheared on
    #: until the stationarity test passes (``analysis.stationarity_test`` on φ, the
    #: rattler-free z, μ and Σ V_na² over the last two windows, 50 samples per window), by
    #: the equilibration's method, then the hand-over and the collisions above
    equilibration: Literal["fixed", "stationary"] = "fixed"
    #: the strain of each window; unset: 5/p (p the target, or at constant volume the
    #: pressure when the test starts; 0.05 at p = 0). It grows by √2 after every failed test
    stationary_window: float | None = None
    #: the means of the two windows, and the trend over the last, within this many standard
    #: errors (strain blocks)
    stationary_tolerance: float = 2.5
    #: the two windows span at least this many decorrelation strains
    stationary_factor: float = 10.0
    #: the test gives up after this much strain: the run goes on, and ``status.json`` records
    #: ``stationarity.passed = false``; unset: no limit
    stationary_max_strain: float | None = None

    def __post_init__(self) -> None:
        # 0 collisions is no collision count: the same scene as unset (a sweep's [along] may
        # give 0 where other runs give a count)
        if self.equilibration_collisions == 0:
            object.__setattr__(self, "equilibration_collisions", None)

    _checks = {
        "equilibration_strain": (_nonneg, "a finite number >= 0"),
        "equilibration_collisions": (lambda v: v >= 0, "an integer >= 0"),
        "stationary_window": (_positive, "a finite number > 0"),
        "stationary_tolerance": (_positive, "a finite number > 0"),
        "stationary_factor": (_positive, "a finite number > 0"),
        "stationary_max_strain": (_positive, "a finite number > 0"),
    }


@dataclass(frozen=True)
class RunSpec:
    """Run length and the runner's cadence (all in strain)."""

    strain: float = 1.0
    #: the run also ends at the first stop (a multiple of ``chunk``) with at least this many
    #: collisions logged, if set: a sample size rather than a strain window
    collisions: int | None = None
    #: the runner stops at every multiple of this (progress, Ctrl-C, flushing)
    chunk: float = 0.01
    #: checkpoint interval (a multiple of it is where ``--resume`` restarts)
    checkpoint_every: float = 0.1
    #: also checkpoint at the first stop this many seconds of wall time after the last one
    #: (a checkpoint changes nothing in the trajectory: resume stays bit for bit)
    checkpoint_seconds: float | None = None
    #: rows buffered per table before a Parquet part is written
    flush_rows: int = 20000
    #: the recorded window must pass the stationarity test (``analysis.stationarity_test``
    #: on its timeseries, at ``prepare.stationary_tolerance`` and ``stationary_factor``):
    #: once the run has its ``collisions``, it is tested, and after each failed test goes on
    #: until the window has grown by √2 and is tested again, up to ``strain``
    stationary: bool = False

    _checks = {
        "strain": (_positive, "a finite number > 0"),
        "chunk": (_positive, "a finite number > 0"),
        "checkpoint_every": (_positive, "a finite number > 0"),
        "flush_rows": (lambda v: v >= 1, "an integer >= 1"),
        "collisions": (lambda v: v >= 1, "an integer >= 1"),
        "checkpoint_seconds": (_positive, "a finite number > 0"),
    }


@dataclass(frozen=True)
class AccuracySpec:
    """Accuracy knobs (see the README for their meaning and defaults). In a scene file,
    ``accuracy = "fast"`` (or ``"exact"``, ``"balanced"``) takes a named preset."""

    max_step: float = 0.05
    trajectory_tol: float = 1e-5
    max_displacement: float = 0.02
    event_tol: float = 1e-10
    force_tol: float = 1e-9
    projection_tol: float = 1e-13
    skin: float = 0.3
    solver_tol: float = 1e-14
    #: how the solves with N are done; unset: "pcg"
    solver: Literal["refactor", "reuse", "pcg"] | None = None
    #: exact events, or fixed strain steps of hard contacts (one LCP each)
    integrator: Literal["events", "steps"] = "events"
    #: the fixed strain step (``integrator = "steps"``; the largest step of a soft model)
    step: float = 1e-4

    _checks = {
        "max_step": (_positive, "a finite number > 0"),
        "step": (_positive, "a finite number > 0"),
        "trajectory_tol": (lambda v: 0 < v <= 0.1, "a number in (0, 0.1]"),
        "max_displacement": (_positive, "a finite number > 0"),
        "event_tol": (lambda v: 0 < v <= 1e-3, "a number in (0, 1e-3]"),
        "force_tol": (_positive, "a finite number > 0"),
        "projection_tol": (_positive, "a finite number > 0"),
        "skin": (_positive, "a finite number > 0"),
        "solver_tol": (lambda v: 1e-16 <= v <= 1e-6, "a number in [1e-16, 1e-6]"),
    }


def _preset(name: str, path: str) -> dict[str, Any]:
    from ._simulation import accuracy_preset

    if name not in ("exact", "balanced", "fast"):
        raise InputError(f'invalid {path} = {name!r}: allowed is "exact", "balanced", "fast" or a table of knobs')
    return dict(accuracy_preset(name))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Collisions:
    """One row per collision (every k-th): id, strain, i, k, v_coll, n_opened and the opened
    contacts with their forces; with ``response`` the linear response (f_coll, Ω_v, Ω_c, Δσ);
    with ``pre_state`` the state just before it (p, σ, z raw and rattler-free, δz, rattlers,
    f_min among rattler-free contacts, rms V_na, N_c)."""

    every: int = 1
    response: bool = True
    pre_state: bool = False

    _checks = {"every": (lambda v: v >= 1, "an integer >= 1")}


@dataclass(frozen=True)
class Openings:
    """One row per contact opening between collisions."""


@dataclass(frozen=True)
class TimeSeries:
    """Macroscopic state every ``interval`` of strain."""

    interval: float = 0.01

    _checks = {"interval": (_positive, "a finite number > 0")}


@dataclass(frozen=True)
class Snapshots:
    """Full configurations every ``interval`` of strain (positions, radii, box, offset,
    velocities; contacts and forces in a second table)."""

    interval: float = 0.5

    _checks = {"interval": (_positive, "a finite number > 0")}


@dataclass(frozen=True)
class ResponseFields:
    """Δf per contact and ΔV per particle, with the configuration, at every k-th collision."""

    every: int = 1000

    _checks = {"every": (lambda v: v >= 1, "an integer >= 1")}


@dataclass(frozen=True)
class VelocityCorrelation:
    """C(γ0, γ) = Σ V_na(γ0)·V_na(γ) / Σ |V_na(γ0)|², from origins every ``origin_every``, sampled
    every ``interval`` over a ``window`` after each origin (seed appendix C)."""

    origin_every: float = 0.1
    window: float = 0.05
    interval: float = 0.001

    _checks = {
        "origin_every": (_positive, "a finite number > 0"),
        "window": (_positive, "a finite number > 0"),
        "interval": (_positive, "a finite number > 0"),
    }


@dataclass(frozen=True)
class Observables:
    """The tables to record; a table that is not named is neither written nor computed."""

    collisions: Collisions | None = None
    openings: Openings | None = None
    timeseries: TimeSeries | None = None
    snapshots: Snapshots | None = None
    response_fields: ResponseFields | None = None
    velocity_correlation: VelocityCorrelation | None = None


@dataclass(frozen=True)
class Scene:
    """A whole run. ``Scene.load(path)`` reads TOML; ``Scene.from_dict`` takes the same
    structure as nested dicts; ``to_dict``/``to_toml`` give it back."""

    system: System = field(default_factory=System)
    ensemble: EnsembleSpec = field(default_factory=lambda: EnsembleSpec(pressure=100.0))
    prepare: Prepare = field(default_factory=Prepare)
    run: RunSpec = field(default_factory=RunSpec)
    accuracy: AccuracySpec = field(default_factory=AccuracySpec)
    observables: Observables = field(default_factory=Observables)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_instance(getattr(self, f.name), f"scene.{f.name}")
        e = self.ensemble
        if e.kind == "pressure" and (e.pressure is None or e.phi is not None):
            raise InputError(
                f"invalid scene.ensemble = pressure {e.pressure!r}, phi {e.phi!r}: allowed with "
                'kind = "pressure" is a pressure and no phi'
            )
        if e.kind == "volume" and (e.phi is None or e.pressure is not None):
            raise InputError(
                f"invalid scene.ensemble = pressure {e.pressure!r}, phi {e.phi!r}: allowed with "
                'kind = "volume" is a phi and no pressure'
            )
        s = self.system
        if (s.model == "soft") != (s.stiffness is not None):
            raise InputError(
                f"invalid scene.system.stiffness = {s.stiffness!r}: allowed is a finite number > 0 "
                'with model = "soft", and none with model = "hard"'
            )
        a = self.accuracy
        if not self.exact_events:
            why = (f'model = "{s.model}"' if s.model == "soft" else 'integrator = "steps"')
            o = self.observables
            for name in ("collisions", "openings", "response_fields"):
                if getattr(o, name) is not None:
                    raise InputError(
                        f"invalid scene.observables.{name} with {why}: allowed are timeseries, "
                        "snapshots and velocity_correlation; only exact events (model \"hard\", "
                        "integrator \"events\") locate collisions and openings and have their response"
                    )
            if self.prepare.equilibration_collisions is not None:
                raise InputError(
                    f"invalid scene.prepare.equilibration_collisions with {why}: allowed is "
                    "equilibration_strain; the method counts no collisions"
                )
        if self.run.stationary and self.observables.timeseries is None:
            raise InputError("invalid scene.run.stationary = true without observables.timeseries: allowed "
                             "with a timeseries (the test reads it)")
        if a.projection_tol > a.event_tol:
            raise InputError(
                f"invalid scene.accuracy.projection_tol = {a.projection_tol!r}: allowed is a number in "
                f"(0, event_tol = {a.event_tol!r}]"
            )

    @property
    def exact_events(self) -> bool:
        """Whether the scene runs exact events (hard contacts, ``integrator = "events"``)."""
        return self.system.model == "hard" and self.accuracy.integrator == "events"

    # ------------------------------------------------------------------ construction

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        """Reads and validates a TOML scene."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise InputError(f"invalid scene path = {str(p)!r}: {e.strerror}; allowed is a readable TOML file") from None
        return cls.from_toml(text)

    @classmethod
    def from_toml(cls, text: str) -> Scene:
        """Parses and validates a TOML scene."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"invalid scene = TOML that does not parse ({e}): allowed is a TOML document") from None
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scene:
        """Validates nested dicts with the structure of the TOML file."""
        return _build(cls, data, "scene")

    # ------------------------------------------------------------------ output

    def to_dict(self) -> dict[str, Any]:
        """Nested dicts, without the unset optional fields (the TOML structure)."""
        return _strip(dataclasses.asdict(self))

    def to_json(self) -> str:
        """The scene as JSON (how it is stored in Parquet metadata)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    def to_toml(self) -> str:
        """The scene as TOML (read back by :meth:`from_toml` to an equal scene)."""
        lines: list[str] = []

        def emit(prefix: str, d: dict[str, Any]) -> None:
            scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
            tables = {k: v for k, v in d.items() if isinstance(v, dict)}
            if scalars or not tables:
                lines.append(f"[{prefix}]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
                lines.append("")
            for k, v in tables.items():
                emit(f"{prefix}.{k}", v)

        for name, section in self.to_dict().items():
            emit(name, section)
        return "\n".join(lines)

    def with_changes(self, **sections: Any) -> Scene:
        """A copy with whole sections replaced, or fields of them given as dicts:
        ``scene.with_changes(run={"strain": 2.0})``."""
        d = self.to_dict()
        for name, value in sections.items():
            if isinstance(value, dict):
                d.setdefault(name, {}).update(value)
            else:
                d[name] = _strip(dataclasses.asdict(value))
        return Scene.from_dict(d)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _strip(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if v is not None and not k.startswith("_")}
    return d


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise InputError(f"invalid {path} = {data!r}: allowed is a table (mapping) of fields")
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            allowed = ", ".join(names) if names else "no fields"
            raise InputError(f"invalid {path}.{key} = {data[key]!r}: unknown field; allowed are {allowed}")
    checks = getattr(cls, "_checks", {})
    kwargs: dict[str, Any] = {}
    for name in names:
        if name not in data:
            continue
        kwargs[name] = _convert(hints[name], data[name], f"{path}.{name}", checks.get(name))
    return cls(**kwargs)


def _check_instance(obj: Any, path: str) -> None:
    """Validates a section given as a Python object, field by field."""
    hints = get_type_hints(type(obj))
    checks = getattr(type(obj), "_checks", {})
    for f in dataclasses.fields(obj):
        _convert(hints[f.name], getattr(obj, f.name), f"{path}.{f.name}", checks.get(f.name))


def _convert(tp: Any, value: Any, path: str, check: tuple[Any, str] | None) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    if origin is not None and type(None) in args:  # Optional[X]
        inner = [a for a in args if a is not type(None)][0]
        if value is None:
            return None
        return _convert(inner, value, path, check)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if tp is AccuracySpec and isinstance(value, str):
            value = _preset(value, path)
        if isinstance(value, tp):
            _check_instance(value, path)
            return value
        if value is True:
            return tp()
        return _build(tp, value, path)
    if origin is Literal:
        if not any(type(value) is type(a) and value == a for a in args):
            allowed = " or ".join(json.dumps(a) for a in args)
            raise InputError(f"invalid {path} = {value!r}: allowed is {allowed}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"invalid {path} = {value!r}: allowed is true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"invalid {path} = {value!r}: allowed is {check[1] if check else 'an integer'}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"invalid {path} = {value!r}: allowed is {check[1] if check else 'a finite number'}")
        value = float(value)
    if check is not None and not check[0](value):
        raise InputError(f"invalid {path} = {value!r}: allowed is {check[1]}")
    return value
