"""Parameter sweeps: one scene template, the parameters to vary, one run per combination.

    asm-rs sweep SWEEP.toml --out DIR [--scheduler ADDRESS] [--processes N]

A sweep file names a template scene and the values of each parameter::

    scene = "default_2d.toml"     # relative to this file; or the scene inline as [template]
    [set]
    "run.strain" = 0.5            # scene fields changed for every run (optional)
    [vary]
    p = [10.0, 100.0, 1000.0]     # short names: p, phi, seed, n, dim
    seed = [1, 2, 3]
    "accuracy.max_step" = [0.05]  # or any scene field by its dotted path (partition: max_step)

and, optionally, fields that follow one varied parameter instead of multiplying the runs, a
value for each of its values in order::

    [along.p]
    "accuracy.step" = [1e-4, 1e-4, 3e-5, 1e-5]   # one per value of p

and fields of one run only, by the path of its folder (a run that needs another method)::

    [at."seed=3/p=10.0"]
    "prepare.equilibration_integrator" = "steps"

and ``ladder = "p"``: each run after the first pressure starts from the end of
the run at the previous pressure (same other parameters) instead of from a random packing.
With ``ladder_stride = k`` a run starts from the run k pressures before it, so that k
chains of pressures run side by side (the first k pressures start from random).

A field whose last name is a column of the recorded tables is partitioned by its dotted path
with ``_`` ("run.strain" as ``run_strain``): a hive-partitioned scan puts a partition's value
in place of a column of the same name.

Layout of a sweep folder::

    DIR/sweep.toml                          the sweep, as validated
    DIR/status.json                         every run: partition, state, strain, error
    DIR/runs/p=100.0/seed=1/                each run's folder (scene.toml, status.json,
                                            checkpoint.npz; see asm_rs.runner)
    DIR/<table>/p=100.0/seed=1/part-*.parquet   each table: one hive-partitioned dataset

``polars.scan_parquet(DIR/"collisions", hive_partitioning=True)``, ``pandas.read_parquet(
DIR/"collisions")`` and :func:`scan` read a table of every run, the partitions as columns.

Runs go to local processes by default, or to a Dask distributed cluster (``client=`` a
``distributed.Client`` or a scheduler address); workers must see ``DIR`` on a shared file
system. Running a sweep again skips finished runs, resumes unfinished ones from their last
checkpoint and retries failed ones; a failed run is recorded with its error and the others go on.
The same sweep with more values (another seed, a pressure at the top of a ladder) or other run
lengths (``run.strain``, ``run.collisions``, ``run.stationary``) extends it: the new runs are
made, each run folder takes the new lengths, and a finished run that now has less than they
ask for resumes from its end, bit for bit with a run made that long at once.
A run that has not started yet may also take another scene (a ladder's higher pressures
while its first ones run).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import fcntl
import itertools
import json
import math
import multiprocessing
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from .errors import InputError, MissingDependencyError
from ._progress import mmss, progress_line
from .runner import _status, _write_atomic, finished, info, run_scene, table_dir
from .scene import RunSpec, Scene, _toml_value, tomllib

__all__ = ["Sweep", "sweep", "sweep_info", "scan", "thin", "ALIASES"]

#: Short parameter names and the scene fields they set.
ALIASES = {
    "p": "ensemble.pressure",
    "phi": "ensemble.phi",
    "seed": "system.seed",
    "n": "system.n",
    "dim": "system.dim",
}

#: the columns of the recorded tables (``runner.TABLES``). A hive-partitioned scan replaces a
#: column by the partition of the same name, so no partition takes one of these names (but
#: the short name phi, whose column at constant volume is the parameter itself)
TABLE_COLUMNS = frozenset({
    # collisions and openings
    "id", "collision", "strain", "i", "k", "v_coll", "f_coll", "omega_v", "omega_c", "delta_sigma", "singular",
    "n_opened", "open_i", "open_k", "f_open", "pressure", "shear_stress", "z", "z_rattler_free", "delta_z",
    "n_rattlers", "f_min", "rms_vna", "n_contacts",
    # timeseries
    "mu", "phi", "kappa", "vna2", "n_events", "max_overlap", "mean_overlap", "max_contact_gap",
    # snapshots, snapshot_contacts, response_forces, response_velocities
    "particle", "radius", "x", "y", "vx", "vy", "vz", "box_length", "lees_edwards_offset", "force", "delta_f",
    "dv_x", "dv_y", "dv_z",
    # velocity_correlation
    "origin", "lag", "c", "vna2_origin",
})


def partition_name(key: str) -> str:
    """The partition (folder and column) name of the parameter ``key`` of ``[vary]``: a short
    name as it is, else the field's last name, or its dotted path with ``_`` where that last
    name is a column of a recorded table ("run.strain" -> "run_strain")."""
    if key in ALIASES:
        return key
    leaf = key.rsplit(".", 1)[-1]
    return key.replace(".", "_") if leaf in TABLE_COLUMNS else leaf


@dataclass(frozen=True)
class Run:
    """One run of a sweep: its partition (name, value) pairs and its scene."""

    partition: tuple[tuple[str, Any], ...]
    scene: Scene
    #: the run this one starts from, on a ladder of pressures (its partition path)
    after: str | None = None

    @property
    def path(self) -> str:
        """The partition as a relative path, ``p=100.0/seed=1``."""
        return "/".join(f"{k}={_hive_value(v)}" for k, v in self.partition)


def _hive_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


@dataclass(frozen=True)
class Sweep:
    """A template scene and the values of each parameter to vary (in partition order)."""

    template: Scene
    vary: tuple[tuple[str, tuple[Any, ...]], ...]
    #: "p": the pressures form a ladder, each run starting from the end of the run at the
    #: previous pressure (``prepare.start_from``) instead of from random
    ladder: str | None = None
    #: on a ladder, each run starts from the run this many pressures before it
    ladder_stride: int = 1
    #: fields set along a varied parameter: (parameter, ((field, one value per its value), ...))
    along: tuple[tuple[str, tuple[tuple[str, tuple[Any, ...]], ...]], ...] = ()
    #: fields set in one run only: (its path, ((field, value), ...))
    at: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    @classmethod
    def build(cls, template: Scene | str | Path | Mapping[str, Any], vary: Mapping[str, Sequence[Any]], ladder: str | None = None,
              ladder_stride: int = 1, along: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
              at: Mapping[str, Mapping[str, Any]] | None = None) -> Sweep:
        """Validates a template (a Scene, a TOML path or a dict) and the parameters."""
        if isinstance(template, Mapping):
            template = Scene.from_dict(dict(template))
        elif not isinstance(template, Scene):
            template = Scene.load(template)
        if not isinstance(vary, Mapping) or not vary:
            raise InputError(f"invalid vary = {vary!r}: allowed is a non-empty table of parameter = [values]")
        items = []
        names = set()
        for key, values in vary.items():
            field = ALIASES.get(key, key)
            if "." not in field:
                _assign({}, field, None, f"vary.{key}")  # raises, naming what is allowed
            name = partition_name(key)
            if name in names:
                raise InputError(f"invalid vary.{key}: partition name {name!r} is given twice")
            names.add(name)
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) == 0:
                raise InputError(f"invalid vary.{key} = {values!r}: allowed is a non-empty list of values")
            for v in values:
                if isinstance(v, str) and any(c in v for c in "/=\\"):
                    raise InputError(f"invalid vary.{key} value {v!r}: allowed is a value without '/', '\\' or '='")
            if len(set(map(_hive_value, values))) != len(values):
                raise InputError(f"invalid vary.{key} = {list(values)!r}: a value is given twice")
            items.append((key, tuple(values)))
        if ladder is not None:
            if ladder != "p" or "p" not in vary:
                raise InputError(f"invalid ladder = {ladder!r}: allowed is \"p\", with p among the parameters to vary")
            if template.ensemble.kind != "pressure":
                raise InputError("invalid ladder = \"p\": allowed only at constant pressure (template ensemble.kind = \"pressure\")")
        if isinstance(ladder_stride, bool) or not isinstance(ladder_stride, int) or ladder_stride < 1 or (ladder_stride != 1 and ladder is None):
            raise InputError(f"invalid ladder_stride = {ladder_stride!r}: allowed is an integer >= 1, with ladder = \"p\"")
        follow = []
        if not isinstance(along or {}, Mapping):
            raise InputError(f"invalid along = {along!r}: allowed is a table [along.PARAMETER] of field = [values]")
        for key, fields in (along or {}).items():
            if key not in vary:
                raise InputError(f"invalid along.{key}: {key!r} is not varied; allowed are {', '.join(vary)}")
            if not isinstance(fields, Mapping) or not fields:
                raise InputError(f"invalid along.{key} = {fields!r}: allowed is a table of field = [values]")
            given = []
            for field, values in fields.items():
                n = len(vary[key])
                if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) != n:
                    raise InputError(f"invalid along.{key}.{field} = {values!r}: allowed is a list of {n} values, "
                                     f"one for each value of {key}")
                _assign({}, ALIASES.get(str(field), str(field)), None, f"along.{key}.{field}")  # a dotted field
                given.append((str(field), tuple(values)))
            follow.append((str(key), tuple(given)))
        if not isinstance(at or {}, Mapping):
            raise InputError(f"invalid at = {at!r}: allowed is a table [at.\"RUN\"] of field = value, RUN a run's path")
        only = []
        for key, fields in (at or {}).items():
            if not isinstance(fields, Mapping) or not fields:
                raise InputError(f"invalid at.{json.dumps(key)} = {fields!r}: allowed is a table of field = value")
            for field in fields:
                _assign({}, ALIASES.get(str(field), str(field)), None, f"at.{json.dumps(key)}.{field}")  # a dotted field
            only.append((str(key), tuple((str(f), v) for f, v in fields.items())))
        sw = cls(template, tuple(items), ladder, ladder_stride, tuple(follow), tuple(only))
        paths = [r.path for r in sw.runs()]  # every combination must be a valid scene
        for key, _ in only:
            if key not in paths:
                raise InputError(f"invalid at.{json.dumps(key)}: no such run; allowed are the sweep's runs ({', '.join(paths[:3])}, ...)")
        return sw

    @classmethod
    def load(cls, path: str | Path) -> Sweep:
        """Reads a sweep file (see the module docstring)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as e:
            raise InputError(f"invalid sweep = {str(path)!r}: {e.strerror}; allowed is a readable TOML file") from None
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"invalid sweep = {str(path)!r}: not TOML ({e})") from None
        return cls.from_dict(data, base=path.parent)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base: str | Path = ".") -> Sweep:
        """The structure of the sweep file: ``scene`` (a path relative to ``base``) or
        ``template`` (the scene inline), and ``vary``."""
        unknown = set(data) - {"scene", "template", "set", "vary", "along", "at", "ladder", "ladder_stride"}
        if unknown:
            raise InputError(f"invalid sweep field(s) {sorted(unknown)}: allowed are scene, template, set, vary, along, at, ladder, ladder_stride")
        if ("scene" in data) == ("template" in data):
            raise InputError("invalid sweep: give exactly one of scene = \"FILE.toml\" and [template]")
        template = Scene.from_dict(data["template"]) if "template" in data else Scene.load(Path(base) / str(data["scene"]))
        changes = data.get("set", {})
        if not isinstance(changes, Mapping):
            raise InputError(f"invalid sweep set = {changes!r}: allowed is a table of field = value")
        if changes:
            d = template.to_dict()
            for name, value in changes.items():
                _assign(d, ALIASES.get(str(name), str(name)), value, f"set.{name}")
            try:
                template = Scene.from_dict(d)
            except InputError as e:
                raise InputError(f"invalid sweep set: {e}") from None
        return cls.build(template, data.get("vary", {}), data.get("ladder"), data.get("ladder_stride", 1), data.get("along"), data.get("at"))

    def runs(self) -> list[Run]:
        """Every combination of the values, in the order of the parameters."""
        out = []
        for combo in itertools.product(*(values for _, values in self.vary)):
            d = self.template.to_dict()
            partition = []
            for (key, values), value in zip(self.vary, combo):
                _assign(d, ALIASES.get(key, key), value, f"vary.{key}")
                partition.append((partition_name(key), value))
                for field, along in dict(self.along).get(key, ()):
                    _assign(d, ALIASES.get(field, field), along[values.index(value)], f"along.{key}.{field}")
            try:
                scene = Scene.from_dict(d)
            except InputError as e:
                where = ", ".join(f"{k} = {v!r}" for k, v in partition)
                raise InputError(f"invalid sweep run ({where}): {e}") from None
            # partition values as the scene holds them (10 -> 10.0 for a float field)
            valid = scene.to_dict()
            for j, (key, _) in enumerate(self.vary):
                node = valid
                for part in ALIASES.get(key, key).split("."):
                    node = node[part]
                partition[j] = (partition[j][0], node)
            run = Run(tuple(partition), scene)
            fields = dict(self.at).get(run.path)
            if fields:
                for field, value in fields:
                    _assign(d, ALIASES.get(field, field), value, f"at.{json.dumps(run.path)}.{field}")
                try:
                    run = Run(run.partition, Scene.from_dict(d))
                except InputError as e:
                    raise InputError(f"invalid sweep run at.{json.dumps(run.path)}: {e}") from None
            out.append(run)
        if self.ladder is None:
            return out
        # each run after the first pressures starts from the run ladder_stride pressures
        # before it, with the same other parameters
        j = [k for k, _ in self.vary].index("p")
        last: dict[tuple[Any, ...], list[Run]] = {}
        chained = []
        for r in out:  # for fixed other parameters, the pressures come in their given order
            others = tuple(v for i, (_, v) in enumerate(r.partition) if i != j)
            before = last.setdefault(others, [])
            if len(before) >= self.ladder_stride:
                prev = before[-self.ladder_stride]
                rel = "/".join([".."] * len(Path(r.path).parts) + [prev.path])
                r = Run(r.partition, r.scene.with_changes(prepare={"start_from": rel}), prev.path)
            before.append(r)
            chained.append(r)
        return chained

    def to_toml(self) -> str:
        """The sweep with its template inline (read back by :meth:`from_dict` to an equal sweep)."""
        vary = "\n".join(f"{json.dumps(k)} = [{', '.join(_toml_value(v) for v in vals)}]" for k, vals in self.vary)
        body = "\n".join("[template." + line[1:] if line.startswith("[") else line for line in self.template.to_toml().splitlines())
        along = "".join(f"\n[along.{json.dumps(k)}]\n" + "".join(f"{json.dumps(f)} = [{', '.join(_toml_value(v) for v in vals)}]\n" for f, vals in fields)
                        for k, fields in self.along)
        along += "".join(f"\n[at.{json.dumps(k)}]\n" + "".join(f"{json.dumps(f)} = {_toml_value(v)}\n" for f, v in fields) for k, fields in self.at)
        head = f"ladder = {json.dumps(self.ladder)}\n" if self.ladder else ""
        head += f"ladder_stride = {self.ladder_stride}\n" if self.ladder_stride != 1 else ""
        head += "\n" if head else ""
        return f"{head}[vary]\n{vary}\n{along}\n{body}\n"


#: The run fields a sweep may change and keep its runs: how long each one records.
RUN_LENGTHS = ("strain", "collisions", "stationary")


def _grows(old: Sweep, new: Sweep, out: Path) -> str:
    """Why ``new`` does not extend ``old`` (empty if it does): it must hold every run of
    ``old``, each with the same scene but for the run lengths, and may add runs; a run that
    has not started (no ``status.json`` in ``out``) may take another scene."""
    runs = {r.path: r for r in new.runs()}
    base = RunSpec()
    for r in old.runs():
        if r.path not in runs:
            return f"its run {r.path} is not in the new one"
        started = (out / "runs" / r.path / "status.json").is_file()
        if started and _with_lengths(r.scene, base).to_toml() != _with_lengths(runs[r.path].scene, base).to_toml():
            return f"its run {r.path} has another scene"
    return ""


def _extend(out: Path, old: Sweep, new: Sweep) -> None:
    """Gives every run folder of ``old`` the run lengths of ``new`` (its scene.toml), so that
    runs which now have less than they ask for resume from their last checkpoint (the runs
    ``new`` adds start as new ones). On a ladder, a run that had started from the end of an
    extended run keeps that start."""
    for r in old.runs():
        path = out / "runs" / r.path / "scene.toml"
        if path.is_file():
            text = _with_lengths(Scene.load(path), new.template.run).to_toml()
            _write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))


def _with_lengths(scene: Scene, run: Any) -> Scene:
    d = scene.to_dict()
    d["run"] = {k: v for k, v in {**d["run"], **{k: getattr(run, k) for k in RUN_LENGTHS}}.items() if v is not None}
    return Scene.from_dict(d)


def _assign(d: dict[str, Any], field: str, value: Any, where: str) -> None:
    """Sets the dotted scene ``field`` in the nested dict ``d``."""
    *sections, leaf = field.split(".")
    if not sections:
        raise InputError(
            f"invalid {where}: allowed is a short name ({', '.join(ALIASES)}) or a scene field by "
            "its dotted path, e.g. \"run.strain\""
        )
    node = d
    for sec in sections:
        node = node.setdefault(sec, {})
        if not isinstance(node, dict):
            raise InputError(f"invalid {where}: {field!r} is not a scene field")
    node[leaf] = value


# ---------------------------------------------------------------------- one run (on a worker)


def _run_one(run_dir: str, scene_toml: str, partition: str) -> dict[str, Any]:
    """Runs (or resumes, or skips) one run of a sweep; never raises for the run's own errors."""
    out = Path(run_dir)
    t0 = time.perf_counter()
    status = _read_json(out / "status.json")
    if finished(Scene.from_toml(scene_toml), status):
        return {**status, "skipped": True, "wall_s": 0.0, "rows": _rows(out)}
    _interrupted.clear()
    _running.set()
    try:
        if _started(out) or ((out / "preparation.npz").is_file() and status.get("state") != "failed"):
            run_scene(None, out, resume=True)
        else:
            # nothing to resume (a new run, or one that failed while preparing): from scratch
            shutil.rmtree(out, ignore_errors=True)
            depth = len(Path(partition).parts) + 1
            run_scene(Scene.from_toml(scene_toml), out, tables=("/".join([".."] * depth), partition))
    except Exception as e:  # recorded, so that the other runs go on
        status = _read_json(out / "status.json")
        if status.get("state") != "failed":
            out.mkdir(parents=True, exist_ok=True)
            _status(out, state="failed", strain=float(status.get("strain", 0.0)), error=f"{type(e).__name__}: {e}")
    finally:
        _running.clear()
        if _driver is not None and os.getppid() != _driver:
            os._exit(0)
    return {**_read_json(out / "status.json"), "skipped": False, "wall_s": time.perf_counter() - t0, "rows": _rows(out)}


def _started(run: Path) -> bool:
    """Whether a run folder has a state to resume from (past its preparation)."""
    return (run / "checkpoint.npz").is_file() or (run / "equilibration.npz").is_file()


def _rows(out: Path) -> dict[str, int]:
    try:
        return dict(info(out)["rows"])
    except InputError:
        return {}


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return {}


# ---------------------------------------------------------------------- the driver


def sweep(
    template: Scene | str | Path | Mapping[str, Any] | Sweep,
    vary: Mapping[str, Sequence[Any]] | None = None,
    out: str | Path = "sweep",
    *,
    client: Any = None,
    processes: int | None = None,
    progress: bool = False,
) -> pa.Table:
    """Runs every combination of ``vary`` on ``template`` into the sweep folder ``out``.

    ``template`` is a Scene, a scene TOML path or dict (with ``vary``), or a :class:`Sweep`.
    ``client`` is a ``distributed.Client`` or a scheduler address (``"tcp://host:8786"``);
    without it the runs go to ``processes`` local processes (default: one per core). A
    sweep folder that exists must hold the same sweep, or one that extends it (see the
    module docstring): its finished runs are skipped, the unfinished resumed, the failed
    retried. One driver runs a folder at a time (``DIR/.sweep.lock``). Returns one row per run: the partition columns,
    ``state`` (done, failed), ``strain``, ``collisions`` (rows of its collisions table),
    ``error``, ``wall_s`` and ``skipped`` (already finished when its task started).
    """
    sw = template if isinstance(template, Sweep) else Sweep.build(template, vary or {})
    out = Path(out)
    runs = sw.runs()
    text = sw.to_toml()
    if not (out / "sweep.toml").is_file() and out.exists() and any(out.iterdir()):
        raise InputError(f"invalid out = {str(out)!r}: the folder exists and is not empty; allowed is a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    with _lock(out):
        if (out / "sweep.toml").is_file():
            old = Sweep.from_dict(tomllib.loads((out / "sweep.toml").read_text()))
            if old.to_toml() != text:
                why = _grows(old, sw, out)
                if why:
                    raise InputError(
                        f"invalid out = {str(out)!r}: it holds another sweep ({why}); allowed is the same sweep "
                        f"(to resume it), the same with more values or other run lengths "
                        f"({', '.join(f'run.{k}' for k in RUN_LENGTHS)}: to extend it) or a new folder"
                    )
                _extend(out, old, sw)
        return _sweep_locked(sw, out, runs, text, client, processes, progress)


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """One driver a sweep folder: a second one (a sweep started twice, or ``asm-rs reproduce``
    beside a running sweep) would run the same runs twice, into the same tables. The lock
    (``flock`` on ``DIR/.sweep.lock``) goes with its process, however that ends."""
    with open(out / ".sweep.lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise InputError(f"invalid out = {str(out)!r}: another driver is running this sweep (it holds "
                             f"{out / '.sweep.lock'}); allowed is one at a time: asm-rs info {out} shows where it stands, "
                             "and asm-rs reproduce --no-run analyses its finished runs") from None
        yield


def _sweep_locked(sw: Sweep, out: Path, runs: list[Run], text: str, client: Any, processes: int | None, progress: bool) -> pa.Table:
    (out / "sweep.toml").write_text(text, encoding="utf-8")

    results: dict[str, dict[str, Any]] = {}
    todo = []
    for r in runs:
        st = _read_json(out / "runs" / r.path / "status.json")
        if finished(r.scene, st):
            results[r.path] = {**st, "skipped": True, "wall_s": 0.0, "rows": _rows(out / "runs" / r.path)}
        else:
            todo.append(r)
    bar = _Progress(out, runs, progress)
    _write_summary(out, runs, results)
    if todo:
        with _backend(client, processes, len(todo)) as backend:
            _drive(backend, out, runs, todo, results, bar)
    bar.update(results, final=True)
    return _summary_table(runs, results)


def _drive(backend: _Local | _Dask, out: Path, runs: list[Run], todo: list[Run], results: dict[str, dict[str, Any]], bar: _Progress) -> None:
    """Submits each run once its predecessor on a ladder (if any) is done, and collects them.
    A local worker process that dies breaks the pool: it is restarted and the runs it held
    resume from their checkpoints (at most once per run, and twice more)."""
    pending = {r.path: r for r in _in_order(out, todo)}
    flying: dict[Any, Run] = {}
    try:
        _drive_loop(backend, out, runs, todo, results, bar, pending, flying)
    except KeyboardInterrupt:
        # SIGINT sent to the driver alone (after Ctrl-C in a terminal the workers have their
        # own): the runs in progress stop and save, and are collected as interrupted
        backend.interrupt()
        for f, r in flying.items():
            try:
                results[r.path] = f.result()
            except Exception:  # a broken pool: the run resumes from its checkpoint
                pass
        _write_summary(out, runs, results)
        raise
    _write_summary(out, runs, results)


def _in_order(out: Path, todo: list[Run]) -> list[Run]:
    """The runs to do in the order they start: those begun before first (a sweep stopped
    halfway finishes what it spent on), then those with the most runs still to do after them
    on their ladder (the sweep's wall time is that of its longest chain), in their given
    order otherwise."""
    after = {r.path: r.after for r in todo}
    below = dict.fromkeys(after, 1)
    for path in after:  # a run adds itself to every run it starts from, directly or not
        prev = after[path]
        while prev in below:
            below[prev] += 1
            prev = after[prev]
    return sorted(todo, key=lambda r: (not _started(out / "runs" / r.path), -below[r.path]))


def _drive_loop(backend: _Local | _Dask, out: Path, runs: list[Run], todo: list[Run], results: dict[str, dict[str, Any]],
                bar: _Progress, pending: dict[str, Run], flying: dict[Any, Run]) -> None:
    restarts, broken = 0, False
    while pending or flying:
        for path, r in list(pending.items()):
            # a run that has its start (a resume, or an extension) waits for nothing
            waits = r.after and not _started(out / "runs" / path)
            before = results.get(r.after or "", {}).get("state") if waits else "done"
            if before == "done" and len(flying) < backend.slots:
                flying[backend.submit(_run_one, str(out / "runs" / path), r.scene.to_toml(), path)] = r
                del pending[path]
            elif before == "failed":
                results[path] = {"state": "failed", "error": f"not run: the run it starts from ({r.after}) failed"}
                del pending[path]
        done = [f for f in flying if f.done()]
        if not done:
            time.sleep(0.2)
            bar.update(results)
            continue
        for f in done:
            r = flying.pop(f)
            try:
                results[r.path] = f.result()
            except cf.process.BrokenProcessPool:
                broken = True
                pending[r.path] = r
            except Exception as e:  # Dask's KilledWorker after its retries
                results[r.path] = {"state": "failed", "error": f"{type(e).__name__}: {e}"}
        _write_summary(out, runs, results)
        if broken and not flying:
            broken = False
            restarts += 1
            if restarts > len(todo) + 2:
                for path in pending:
                    st = _read_json(out / "runs" / path / "status.json")
                    results[path] = {**st, "state": "failed", "error": "its worker process died in every attempt; run the sweep again to resume"}
                pending.clear()
            else:
                backend.restart()


def _summary_rows(runs: list[Run], results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for r in runs:
        res = results.get(r.path, {})
        rows.append({
            **dict(r.partition),
            "state": res.get("state", "pending"),
            "strain": float(res.get("strain", 0.0)),
            "collisions": res.get("rows", {}).get("collisions"),
            "error": res.get("error"),
            "wall_s": float(res.get("wall_s", 0.0)),
            "skipped": bool(res.get("skipped", False)),
        })
    return rows


def _summary_table(runs: list[Run], results: dict[str, dict[str, Any]]) -> pa.Table:
    return pa.Table.from_pylist(_summary_rows(runs, results))


def _write_summary(out: Path, runs: list[Run], results: dict[str, dict[str, Any]]) -> None:
    rows = [{"partition": r.path, **row} for r, row in zip(runs, _summary_rows(runs, results))]
    _write_atomic(out / "status.json", lambda p: p.write_text(json.dumps(rows, indent=1)))


def sweep_info(out: str | Path) -> pa.Table:
    """Where each run of the sweep in ``out`` stands, from its ``status.json``: its partition,
    ``start`` (how it is prepared from random, "compression" or "near_jamming", or the run
    it starts from on a ladder), ``state``, ``strain`` and ``collisions`` of the run, the
    stationary equilibration (``stationary``: passed, failed at its cap, or null while under
    way or for another equilibration; ``equilibration_strain``, the strain it took or has
    taken so far; ``tests``; a run done that the sweep, extended, asks for more is "done, to
    extend" until its driver extends it), ``recorded_stationary`` (whether the recorded window passes
    the test, with ``run.stationary``: null without, or before its first test) and
    ``wall_hours`` and ``cpu_hours`` (summed over resumes; the CPU time of a status written
    before it was recorded is its wall time)."""
    out = Path(out)
    if not (out / "sweep.toml").is_file():
        raise InputError(f"invalid sweep folder = {str(out)!r}: no sweep.toml there; allowed is a folder made by a sweep")
    rows = []
    for r in Sweep.load(out / "sweep.toml").runs():
        st = _read_json(out / "runs" / r.path / "status.json")
        t: dict[str, Any] = st["stationarity"] if isinstance(st.get("stationarity"), dict) else {}
        state = st.get("state", "pending")
        if state in ("equilibrating", "preparing") and st.get("stage"):
            state = f"{state} ({st['stage']})"
        elif state in ("interrupted", "failed") and st.get("phase") not in (None, "running"):
            state = f"{state} while {st['phase']}"
        elif state == "done" and not finished(r.scene, st):  # the sweep now asks it for more
            state = "done, to extend"
        rows.append({
            **dict(r.partition),
            "start": r.after or r.scene.prepare.start_from or r.scene.prepare.start,
            "state": state,
            "strain": float(st.get("strain", 0.0)),
            "collisions": st.get("collisions"),
            "stationary": t.get("passed") if t else None,
            "equilibration_strain": float(t["strain"]) if t else st.get("equilibration_strain"),
            "tests": t.get("tests", st.get("tests")) if t or "tests" in st else None,
            "recorded_stationary": (st.get("recorded_stationarity") or {}).get("passed"),
            "wall_hours": float(st.get("wall_seconds", 0.0)) / 3600,
            "cpu_hours": float(st.get("cpu_seconds", st.get("wall_seconds", 0.0))) / 3600,
        })
    return pa.Table.from_pylist(rows)


def scan(out: str | Path, table: str, *, finished: bool = False) -> Any:
    """One table of every run of the sweep in ``out``, as a lazy ``polars.LazyFrame`` with
    the partitions as columns; with ``finished``, of its finished runs only (a sweep read
    while it runs: its runs in progress left out)."""
    import polars as pl

    from .runner import TABLES

    if table not in TABLES:
        raise InputError(f"invalid table = {table!r}: allowed is one of {', '.join(TABLES)}")
    path = Path(out) / table
    if not path.is_dir():
        raise InputError(f"invalid table = {table!r}: the sweep in {str(out)!r} did not record it")
    lazy = pl.scan_parquet(path, hive_partitioning=True)
    if not finished:
        return lazy
    keys = [k for k, _ in Sweep.load(Path(out) / "sweep.toml").runs()[0].partition]  # "run_strain" for "run.strain"
    runs = pl.from_arrow(sweep_info(out))
    assert isinstance(runs, pl.DataFrame)
    done = runs.filter(pl.col("state") == "done").select(keys)
    if done.is_empty():
        raise InputError(f"invalid out = {str(out)!r}: the sweep has no finished run yet; allowed with finished=True is a sweep with one")
    return lazy.join(done.lazy(), on=keys, how="semi")


def thin(out: str | Path, snapshots: int = 10) -> dict[str, int]:
    """Removes from each run of the sweep (or the run) in ``out`` the snapshot parts that
    hold only snapshots before the last ``snapshots`` of its checkpoint, in ``snapshots`` and
    ``snapshot_contacts`` alike; every other table stays whole.

    The analyses read a run's last snapshots only (``asm_rs.reproduce.N_SNAPSHOTS``, 10),
    and snapshots are most of a recorded 3D folder (about 180 kB each at N = 2000): thinned,
    a folder can be kept in version control. The last snapshots are counted up to the run's
    checkpoint, and every part after it is kept, so that a run resumed from there (which drops
    those later parts) still has them. Safe while the sweep runs: parts are written once,
    atomically, and the runner never reads them back.

    Returns the number of parts removed and their bytes (``parts``, ``bytes``).
    """
    import numpy as np
    import pyarrow.parquet as pq

    out = Path(out)
    if isinstance(snapshots, bool) or not isinstance(snapshots, int) or snapshots < 1:
        raise InputError(f"invalid snapshots = {snapshots!r}: allowed is an integer >= 1")
    if (out / "sweep.toml").is_file():
        runs = [out / "runs" / r.path for r in Sweep.load(out / "sweep.toml").runs()]
    elif (out / "scene.toml").is_file():  # a run alone, or one of a sweep's
        runs = [out]
    else:
        raise InputError(f"invalid out = {str(out)!r}: no sweep.toml or scene.toml there; allowed is a run or sweep folder")

    def numbered(table: str, run: Path) -> list[tuple[int, Path]]:
        return sorted((int(p.stem.split("-")[1]), p) for p in table_dir(run, table).glob("part-*.parquet"))

    def strains(part: Path) -> Any:
        return pq.read_table(part, columns=["strain"]).column(0).to_numpy()

    removed = {"parts": 0, "bytes": 0}
    for run in runs:
        if not (run / "checkpoint.npz").is_file():
            continue
        with np.load(run / "checkpoint.npz", allow_pickle=False) as z:
            saved = json.loads(str(z["meta"])).get("parts", {})
        before = [p for n, p in numbered("snapshots", run) if n < saved.get("snapshots", 0)]
        kept = np.unique(np.concatenate([strains(p) for p in before])) if before else np.empty(0)
        if kept.size <= snapshots:
            continue
        first = kept[-snapshots]
        for table in ("snapshots", "snapshot_contacts"):
            for n, part in numbered(table, run):
                if n < saved.get(table, 0) and strains(part).max(initial=-np.inf) < first:
                    removed["bytes"] += part.stat().st_size
                    removed["parts"] += 1
                    part.unlink()
    return removed


# ---------------------------------------------------------------------- execution backends


_driver: int | None = None  # in a local worker: the sweep's driver process
_running = threading.Event()  # in a worker: a run is in progress
_interrupted = threading.Event()  # in a worker: the run in progress was sent SIGINT


def _on_sigint(signum: int, frame: Any) -> None:
    """A local worker's SIGINT: it stops the run in progress as Ctrl-C does, once (a second
    one, as after Ctrl-C in a terminal the driver's arrives beside the terminal's, would cut
    the run's save short); an idle worker ignores it."""
    if _running.is_set() and not _interrupted.is_set():
        _interrupted.set()
        raise KeyboardInterrupt


def _stop_with_driver() -> None:
    """Initialises each local worker: once the sweep's driver process is gone (killed, or its
    batch job ended), the run in progress stops as at Ctrl-C, saving where it is, and the
    worker exits, instead of running on unseen and perhaps beside the same run of a
    restarted sweep."""
    global _driver
    _driver = os.getppid()
    # also where a driver started in the background by a script (`asm-rs sweep ... &`,
    # nohup) passes SIGINT ignored to its workers: an ignored SIGINT would not stop the run
    signal.signal(signal.SIGINT, _on_sigint)

    def watch() -> None:
        while os.getppid() == _driver:
            time.sleep(0.5)
        if _running.is_set():
            os.kill(os.getpid(), signal.SIGINT)  # _run_one exits once the run has saved
        else:
            os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


class _Local:
    """Local worker processes (spawned: no state shared with the driver)."""

    def __init__(self, processes: int) -> None:
        self.processes = processes
        # a run is submitted when a worker is free, so that none waits in the pool's queue
        # (where an interrupt could not reach it)
        self.slots = processes
        self.pool = self._new()

    def _new(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"), initializer=_stop_with_driver)

    def submit(self, fn: Any, *args: Any) -> cf.Future[Any]:
        return self.pool.submit(fn, *args)

    def interrupt(self) -> None:
        """SIGINT to every worker: the runs in progress stop as at Ctrl-C, saving where they
        are (idle workers ignore it)."""
        for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
            try:
                os.kill(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass

    def restart(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = self._new()

    def __enter__(self) -> _Local:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Dask:
    """A Dask distributed cluster; a worker that dies has its task rescheduled by Dask."""

    def __init__(self, client: Any) -> None:
        try:
            import distributed
        except ImportError:
            raise MissingDependencyError("distributed", "sweeps on a Dask cluster (client=)", "dask") from None
        self.own = isinstance(client, str)
        self.client = distributed.Client(client) if self.own else client
        self.slots = math.inf  # the cluster queues the runs itself

    def submit(self, fn: Any, *args: Any) -> Any:
        return self.client.submit(fn, *args, pure=False, key=f"asm-rs-run-{args[2]}-{time.time_ns()}")

    def restart(self) -> None:  # pragma: no cover - Dask reschedules by itself
        raise NotImplementedError

    def interrupt(self) -> None:
        """Nothing: the cluster's workers are the cluster's to stop (their runs resume)."""

    def __enter__(self) -> _Dask:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.own:
            self.client.close()


def _backend(client: Any, processes: int | None, n_runs: int) -> _Local | _Dask:
    if client is not None:
        return _Dask(client)
    if processes is not None and (not isinstance(processes, int) or processes < 1):
        raise InputError(f"invalid processes = {processes!r}: allowed is an integer >= 1")
    return _Local(min(processes or os.cpu_count() or 1, n_runs))


# ---------------------------------------------------------------------- progress


class _Progress:
    """One line on stderr across runs: runs finished and failed, and the part of the sweep done
    (from each run's status.json, which runs update at their checkpoints)."""

    def __init__(self, out: Path, runs: list[Run], enabled: bool) -> None:
        self.out, self.runs, self.enabled = out, runs, enabled
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.frac0: float | None = None  # the part done before this call (finished runs)

    def update(self, results: dict[str, dict[str, Any]], final: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (not final and now - self.last < 1.0):
            return
        self.last = now
        done = sum(1 for r in results.values() if r.get("state") == "done")
        failed = sum(1 for r in results.values() if r.get("state") == "failed")
        # each run's part done: of its strain, or of its collisions if it asks for a number
        # (then with those of an equilibration by collisions)
        parts = 0.0
        stationary: list[float] = []  # the strain of each run equilibrating until stationary
        for r in self.runs:
            st = results.get(r.path) or _read_json(self.out / "runs" / r.path / "status.json")
            state = st.get("state")
            if state == "equilibrating" and st.get("stage") == "stationary":
                stationary.append(float(st.get("equilibration_strain", 0.0)))
            part = 1.0 if state in ("done", "failed") else min(float(st.get("strain", 0.0)) / r.scene.run.strain, 1.0)
            if r.scene.run.collisions and state in ("equilibrating", "running"):
                eq = r.scene.prepare.equilibration_collisions or 0
                n = float(st.get("collisions", 0)) + (eq if state == "running" else 0)
                part = max(part, min(n / (eq + r.scene.run.collisions), 1.0))
            parts += part
        frac = parts / len(self.runs)
        if self.frac0 is None:
            self.frac0 = frac
        wall = now - self.t0
        eta = wall * (1 - frac) / (frac - self.frac0) if frac > self.frac0 else math.inf
        text = f"runs {done}/{len(self.runs)} done, {failed} failed | {100 * frac:.0f} % | {mmss(wall)}, eta {mmss(eta)}"
        if stationary:
            # their length is not known in advance: the part done counts none of it
            lo, hi = min(stationary), max(stationary)
            at = f"{lo:.3g}" if lo == hi else f"{lo:.3g}-{hi:.3g}"
            text += f" | {len(stationary)} equilibrating to stationarity, at {at} strain"
        progress_line(frac, text, final)
