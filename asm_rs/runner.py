"""Running a scene into a run folder of Parquet tables, with checkpoints and resume.

Layout of a run folder::

    DIR/scene.toml              the scene, as validated
    DIR/status.json             state (running, done, interrupted, failed), strain, error, the
                                strains it was resumed from
    DIR/checkpoint.npz          the last checkpoint (engine state and table positions)
    DIR/equilibration.npz       while equilibrating to stationarity or by collisions, its last
                                checkpoint
    DIR/stationarity.parquet    the samples of a stationary equilibration (strain from its
                                start, φ, rattler-free z, μ, Σ V_na²)
    DIR/<table>/part-000000.parquet, part-000001.parquet, ...

A run of a sweep (:mod:`asm_rs.sweeps`) keeps its tables in the sweep's datasets instead,
``SWEEP/<table>/p=…/seed=…/``; its ``DIR/tables.json`` says where.

Each table is a Parquet dataset: a folder of complete files, each written to a temporary name
and renamed into place, so a crash loses at most the rows not yet flushed and never leaves a
corrupt file. ``polars.read_parquet(DIR/"collisions")`` and ``pandas.read_parquet`` read a
table directly. Every file carries the scene (JSON), the asm_rs version and the seed in its
key-value metadata.

The runner stops at every multiple of ``run.chunk`` and of each sampling interval; at every
stop the engine is canonicalised (forces re-solved, caches emptied), so a run resumed from a
checkpoint continues bit for bit: no event lost, none duplicated.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ._asm_rs import _Preparation, __version__
from ._events import event_table
from ._progress import mmss, progress_line
from ._simulation import Simulation
from .errors import AsmError, InputError
from .scene import Scene

__all__ = ["run_scene", "info", "TABLES", "read_table"]

#: Every table a run can write.
TABLES = (
    "collisions",
    "openings",
    "timeseries",
    "snapshots",
    "snapshot_contacts",
    "response_forces",
    "response_velocities",
    "velocity_correlation",
)

_GRID_EPS = 1e-9


def _on_grid(t: float, step: float) -> bool:
    x = t / step
    return abs(x - round(x)) < _GRID_EPS


def _next_on_grid(t: float, step: float) -> float:
    return (math.floor(t / step + _GRID_EPS) + 1) * step


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class _Table:
    """A table written as numbered Parquet parts, flushed in groups of rows."""

    def __init__(self, path: Path, metadata: dict[bytes, bytes], flush_rows: int, parts: int) -> None:
        self.dir = path
        self.dir.mkdir(parents=True, exist_ok=True)
        self.metadata = metadata
        self.flush_rows = flush_rows
        self.parts = parts
        self.buffer: list[pa.Table] = []
        self.buffered = 0

    def append(self, t: pa.Table) -> None:
        if t.num_rows == 0:
            return
        self.buffer.append(t)
        self.buffered += t.num_rows
        if self.buffered >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if not self.buffer:
            return
        t = pa.concat_tables(self.buffer)
        t = t.replace_schema_metadata({**(t.schema.metadata or {}), **self.metadata})
        path = self.dir / f"part-{self.parts:06d}.parquet"
        _write_atomic(path, lambda p: pq.write_table(t, p, compression="zstd"))
        self.parts += 1
        self.buffer.clear()
        self.buffered = 0

    def truncate(self) -> None:
        """Removes parts written after the checkpoint this table was restored to."""
        for p in self.dir.glob("part-*.parquet"):
            if int(p.stem.split("-")[1]) >= self.parts:
                p.unlink()
        for p in self.dir.glob(".*.tmp"):
            p.unlink()


@dataclass
class _Progress:
    total: float
    enabled: bool
    t0: float = field(default_factory=time.perf_counter)
    ev0: int = 0
    strain0: float = 0.0
    last: float = 0.0
    collisions: int | None = None
    run: Any = None
    c0: int = 0

    def __post_init__(self) -> None:
        if self.run is not None:
            self.c0 = self.run.n_collisions

    def update(self, sim: Simulation, final: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (not final and now - self.last < 0.25):
            return
        self.last = now
        done = min(sim.strain / self.total, 1.0)
        wall = max(time.perf_counter() - self.t0, 1e-9)
        rate = (sim.n_events - self.ev0) / wall
        speed = (sim.strain - self.strain0) / wall
        eta = (self.total - sim.strain) / speed if speed > 0 else float("inf")
        extra = ""
        if self.collisions is not None and self.run is not None:
            # a sample-size target: whichever end comes first
            n = self.run.n_collisions
            if n >= self.collisions and self.run.scene.run.stationary:
                # then on until the recorded window passes (its end is not known in advance)
                extra = f" | recording until stationary: {len(self.run.tests)} tests"
            elif n / self.collisions > done:
                done = min(n / self.collisions, 1.0)
                gained = n - self.c0
                eta = wall * (self.collisions - n) / gained if gained > 0 else float("inf")
        z = 2 * len(sim.forces) / sim.n
        progress_line(done, f"strain {sim.strain:.4f}/{self.total:g} | {rate:7.0f} events/s | p {sim.pressure:.4g} | z {z:.3f} | eta {mmss(eta)}{extra}", final)


def _strict_json(test: dict[str, Any]) -> dict[str, Any]:
    """A stationarity test's row for status.json, which is strict JSON: a z-score over a zero
    error (inf) is written as null."""
    return {k: v if not isinstance(v, float) or math.isfinite(v) else None for k, v in test.items()}


def _status(out: Path, **kw: Any) -> None:
    """Writes status.json; where the run was resumed from is kept: the strains (``resumes``)
    and, for an equilibration by collisions, its counts (``equilibration_resumes``); so is the
    outcome of a stationary equilibration (``stationarity``)."""
    try:
        before = json.loads((out / "status.json").read_text())
    except (OSError, ValueError):
        before = {}
    d = {"asm_rs_version": __version__, **kw}
    d.setdefault("resumes", before.get("resumes", []))
    for key in ("equilibration_resumes", "stationarity"):
        if key in before:
            d.setdefault(key, before[key])
    _write_atomic(out / "status.json", lambda p: p.write_text(json.dumps(d, indent=1)))


def _state_row(s: Simulation) -> dict[str, pa.Array]:
    """One row of the timeseries table: the macroscopic state now."""
    rat = s.rattlers()
    contacts = s.contacts
    keep = ~(rat[contacts[:, 0]] | rat[contacts[:, 1]]) if len(contacts) else np.zeros(0, bool)
    n_rf = int((~rat).sum())
    z_rf = 2.0 * int(keep.sum()) / n_rf if n_rf else 0.0
    p = s.pressure
    return {
        "strain": pa.array([s.strain]),
        "pressure": pa.array([p]),
        "shear_stress": pa.array([s.shear_stress]),
        "mu": pa.array([s.shear_stress / p if p > 0 else float("nan")]),
        "phi": pa.array([s.packing_fraction]),
        "kappa": pa.array([s.dilation_rate]),
        "z": pa.array([2.0 * len(contacts) / s.n]),
        "z_rattler_free": pa.array([z_rf]),
        "delta_z": pa.array([2.0 * s.dim - z_rf if n_rf else None], pa.float64()),
        "n_rattlers": pa.array([int(rat.sum())], pa.int64()),
        "vna2": pa.array([float(np.sum(s.nonaffine_velocities**2))]),
        "n_contacts": pa.array([len(contacts)], pa.int64()),
        "n_events": pa.array([s.n_events], pa.int64()),
        "max_overlap": pa.array([s.max_overlap]),
        "mean_overlap": pa.array([s.mean_overlap]),
        "max_contact_gap": pa.array([float(np.abs(s.contact_gaps).max()) if len(contacts) else 0.0]),
    }


class _Run:
    """State of one run between stops."""

    def __init__(self, scene: Scene, out: Path, sim: Simulation, parts: dict[str, int], meta: dict[str, Any]) -> None:
        self.scene = scene
        self.out = out
        self.sim = sim
        obs = scene.observables
        md = {
            b"asm_rs.scene": scene.to_json().encode(),
            b"asm_rs.version": __version__.encode(),
            b"asm_rs.seed": str(scene.system.seed).encode(),
        }
        wanted = [name for name in TABLES if self._wants(name)]
        self.tables = {
            name: _Table(table_dir(out, name), md, scene.run.flush_rows, parts.get(name, 0)) for name in wanted
        }
        self.n_collisions: int = meta.get("n_collisions", 0)
        # the recorded window's stationarity tests (run.stationary), on its timeseries samples
        from .analysis import STATIONARY_COLUMNS

        self.series: dict[str, list[float]] = {k: [] for k in ("strain", *STATIONARY_COLUMNS)}
        self.tests: list[dict[str, Any]] = meta.get("stationarity_tests", [])
        # open velocity-correlation windows: origin strain -> V_na at the origin
        self.vc_refs: dict[float, np.ndarray] = {float(k): np.asarray(v) for k, v in meta.get("vc_refs", {}).items()}
        c = obs.collisions
        sim.set_observe(
            response_every=c.every if c is not None and c.response else 0,
            pre_state_every=c.every if c is not None and c.pre_state else 0,
            fields_every=obs.response_fields.every if obs.response_fields is not None else 0,
        )

    def _wants(self, name: str) -> bool:
        o = self.scene.observables
        return {
            "collisions": o.collisions,
            "openings": o.openings,
            "timeseries": o.timeseries,
            "snapshots": o.snapshots,
            "snapshot_contacts": o.snapshots,
            "response_forces": o.response_fields,
            "response_velocities": o.response_fields,
            "velocity_correlation": o.velocity_correlation,
        }[name] is not None

    # ------------------------------------------------------------------ stops

    def stops(self) -> Iterator[float]:
        """The stops after the current strain, up to the end of the run."""
        total = self.scene.run.strain
        while True:
            t = self.sim.strain
            if t >= total * (1 - 1e-12) or self.enough():
                return
            grids = [self.scene.run.chunk, self.scene.run.checkpoint_every]
            o = self.scene.observables
            if o.timeseries is not None:
                grids.append(o.timeseries.interval)
            if o.snapshots is not None:
                grids.append(o.snapshots.interval)
            if o.velocity_correlation is not None:
                grids.append(o.velocity_correlation.origin_every)
                if self.vc_refs:
                    grids.append(o.velocity_correlation.interval)
            yield min(min(_next_on_grid(t, g) for g in grids), total)

    def at_stop(self, t: float) -> None:
        self.sim.canonicalize()
        self._events()
        o = self.scene.observables
        if o.timeseries is not None and _on_grid(t, o.timeseries.interval):
            self._timeseries()
        if o.snapshots is not None and _on_grid(t, o.snapshots.interval):
            self._snapshot()
        if o.velocity_correlation is not None:
            self._velocity_correlation(t)

    def enough(self) -> bool:
        """Whether the run has logged the collisions its scene asks for (``run.collisions``)
        and, with ``run.stationary``, its recorded window passes the stationarity test."""
        n = self.scene.run.collisions
        if n is not None and self.n_collisions < n:
            return False
        if not self.scene.run.stationary:
            return n is not None
        if self.tests and self.tests[-1]["passed"]:
            return True
        s = self.series["strain"]
        span = s[-1] - s[0] if s else 0.0
        if len(s) < 10 or (self.tests and span < math.sqrt(2.0) * self.tests[-1]["window"] * (1 - 1e-9)):
            return False
        import polars as pl

        from .analysis import stationarity_test

        pr = self.scene.prepare
        try:
            t = stationarity_test(pl.DataFrame({k: np.asarray(v) for k, v in self.series.items()}),
                                  tolerance=pr.stationary_tolerance, factor=pr.stationary_factor).to_pylist()[0]
        except InputError:  # too few finite samples yet (μ is NaN while p = 0): go on
            return False
        self.tests.append(_strict_json(t))
        return bool(t["passed"])

    def read_series(self) -> None:
        """The recorded samples so far, from the timeseries written up to the checkpoint (on
        a resume: the run may have recorded without ``run.stationary`` before)."""
        if self.scene.run.stationary and any(self.tables["timeseries"].dir.glob("part-*.parquet")):
            t = pq.read_table(self.tables["timeseries"].dir, columns=list(self.series)).sort_by("strain")
            self.series = {k: t[k].to_pylist() for k in self.series}

    def recorded_stationarity(self) -> dict[str, Any]:
        """For ``status.json``: the last test of the recorded window (``run.stationary``)."""
        if not self.scene.run.stationary:
            return {}
        t = self.tests[-1] if self.tests else {}
        return {"recorded_stationarity": {"passed": bool(t.get("passed", False)), "window": t.get("window"),
                                          "tests": len(self.tests), "last_test": t}}

    def checkpoint_due(self, t: float) -> bool:
        return _on_grid(t, self.scene.run.checkpoint_every) or t >= self.scene.run.strain * (1 - 1e-12)

    # ------------------------------------------------------------------ tables

    def _events(self) -> None:
        c = self.sim._sim.event_columns(take=True)
        coll = np.asarray(c["is_collision"], dtype=bool)
        o = self.scene.observables
        if "openings" in self.tables:
            m = ~coll
            self.tables["openings"].append(
                pa.table({
                    "id": pa.array(np.asarray(c["id"])[m]),
                    "strain": pa.array(np.asarray(c["strain"])[m]),
                    "i": pa.array(np.asarray(c["i"])[m]),
                    "k": pa.array(np.asarray(c["k"])[m]),
                })
            )
        idx = np.flatnonzero(coll)
        numbers = self.n_collisions + np.arange(len(idx))
        self.n_collisions += len(idx)
        if "collisions" in self.tables and o.collisions is not None:
            sel = idx[numbers % o.collisions.every == 0]
            self.tables["collisions"].append(self._collision_rows(c, sel, self.n_collisions - len(idx)))
        if "response_forces" in self.tables:
            self._fields(c, idx)

    def _collision_rows(self, c: dict[str, Any], sel: np.ndarray, first: int) -> pa.Table:
        o = self.scene.observables.collisions
        assert o is not None
        groups = ("event",) + (("response",) if o.response else ()) + (("pre_state",) if o.pre_state else ())
        return event_table(c, self.scene.system.dim, first, sel, groups, kind=False)

    def _fields(self, c: dict[str, Any], idx: np.ndarray) -> None:
        axes = "xyz"[: self.scene.system.dim]
        for j in idx:
            f = c["fields"][j]
            if f is None:
                continue
            ev = int(c["id"][j])
            self.tables["response_forces"].append(
                pa.table({
                    "id": pa.array(np.full(len(f["forces"]), ev, dtype=np.int64)),
                    "i": pa.array(f["contacts"][:, 0]),
                    "k": pa.array(f["contacts"][:, 1]),
                    "force": pa.array(f["forces"]),
                    "delta_f": pa.array(f["delta_f"]),
                })
            )
            n = f["positions"].shape[0]
            d: dict[str, pa.Array] = {
                "id": pa.array(np.full(n, ev, dtype=np.int64)),
                "particle": pa.array(np.arange(n, dtype=np.int64)),
                "radius": pa.array(self.sim.radii),
            }
            for a, name in enumerate(axes):
                d[name] = pa.array(f["positions"][:, a])
            for a, name in enumerate(axes):
                d[f"dv_{name}"] = pa.array(f["delta_v"][:, a])
            d["box_length"] = pa.array(np.full(n, f["box_length"]))
            d["lees_edwards_offset"] = pa.array(np.full(n, f["offset"]))
            self.tables["response_velocities"].append(pa.table(d))

    def _timeseries(self) -> None:
        row = _state_row(self.sim)
        self.tables["timeseries"].append(pa.table(row))
        if self.scene.run.stationary:
            for k, v in self.series.items():
                v.append(float(row[k][0].as_py()))

    def _snapshot(self) -> None:
        s = self.sim
        axes = "xyz"[: s.dim]
        n = s.n
        d: dict[str, Any] = {
            "strain": np.full(n, s.strain),
            "particle": np.arange(n, dtype=np.int64),
            "radius": s.radii,
        }
        pos, vel = s.positions, s.velocities
        for a, name in enumerate(axes):
            d[name] = pos[:, a]
        for a, name in enumerate(axes):
            d[f"v{name}"] = vel[:, a]
        d["box_length"] = np.full(n, s.box_length)
        d["lees_edwards_offset"] = np.full(n, s.lees_edwards_offset)
        self.tables["snapshots"].append(pa.table(d))
        c = s.contacts
        self.tables["snapshot_contacts"].append(
            pa.table({"strain": np.full(len(c), s.strain), "i": c[:, 0], "k": c[:, 1], "force": s.forces})
        )

    def _velocity_correlation(self, t: float) -> None:
        o = self.scene.observables.velocity_correlation
        assert o is not None
        v = self.sim.nonaffine_velocities
        rows: dict[str, list[float]] = {"origin": [], "strain": [], "lag": [], "c": [], "vna2_origin": [], "vna2": []}
        vv = float(np.sum(v * v))

        def row(origin: float, lag: float, ref: np.ndarray) -> None:
            # the seed's C(γ0, γ) = <V0|V> / sqrt(<V0|V0><V|V>) (its appendix C)
            norm = float(np.sum(ref * ref))
            rows["origin"].append(origin)
            rows["strain"].append(t)
            rows["lag"].append(lag)
            rows["c"].append(float(np.sum(ref * v)) / math.sqrt(norm * vv) if norm * vv > 0 else float("nan"))
            rows["vna2_origin"].append(norm)
            rows["vna2"].append(vv)

        for origin, ref in list(self.vc_refs.items()):
            lag = t - origin
            if lag > o.window * (1 + 1e-9):
                del self.vc_refs[origin]
                continue
            if _on_grid(lag, o.interval):
                row(origin, lag, ref)
        if _on_grid(t, o.origin_every):
            origin = round(t / o.origin_every) * o.origin_every
            self.vc_refs[origin] = v.copy()
            row(origin, 0.0, v)
        if rows["c"]:
            self.tables["velocity_correlation"].append(pa.table(rows))

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> None:
        for t in self.tables.values():
            t.flush()
        st = self.sim.save_state()
        meta = {
            "asm_rs_version": __version__,
            "parts": {name: t.parts for name, t in self.tables.items()},
            "n_collisions": self.n_collisions,
            "stats": st.pop("stats"),
            "vc_origins": list(self.vc_refs),
            **({"stationarity_tests": self.tests} if self.scene.run.stationary else {}),
        }
        arrays: dict[str, Any] = {k: np.asarray(v) for k, v in st.items()}
        for j, ref in enumerate(self.vc_refs.values()):
            arrays[f"vc_ref_{j}"] = ref
        arrays["meta"] = np.asarray(json.dumps(meta))
        _write_atomic(self.out / "checkpoint.npz", lambda p: _savez(p, arrays))

    def flush(self) -> None:
        for t in self.tables.values():
            t.flush()


def _savez(path: Path, arrays: dict[str, Any]) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _save_state(path: Path, sim: Simulation, meta: dict[str, Any]) -> None:
    """Saves ``sim`` (and ``meta``) atomically as a checkpoint that :func:`_load_checkpoint` reads."""
    state = sim.save_state()
    meta = {"stats": state.pop("stats"), "vc_origins": [], **meta}
    arrays = {k: np.asarray(v) for k, v in state.items()} | {"meta": np.asarray(json.dumps(meta))}
    _write_atomic(path, lambda p: _savez(p, arrays))


def _load_checkpoint(out: Path, name: str = "checkpoint.npz") -> tuple[Simulation, dict[str, Any]]:
    with np.load(out / name, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    refs = {}
    for j, origin in enumerate(meta.get("vc_origins", [])):
        refs[origin] = arrays.pop(f"vc_ref_{j}")
    meta["vc_refs"] = refs
    state: dict[str, Any] = {}
    for k, v in arrays.items():
        state[k] = v.tolist()
    state["stats"] = meta["stats"]
    return Simulation.restore(state), meta


def _prepare(scene: Scene, out: Path, status: Any, progress: bool, resume: bool) -> Simulation:
    """The scene's preparation: its start (from random, or from the run ``prepare.start_from``),
    then the compression and ``prepare.equilibration_strain`` a chunk (0.01 strain) at a time.
    With ``run.checkpoint_seconds`` it saves ``preparation.npz`` between chunks, so that a
    killed preparation resumes from there bit for bit."""
    path = out / "preparation.npz"
    if resume and path.is_file():
        sim, meta = _load_checkpoint(out, path.name)
        prep = _Preparation.from_dict(meta["preparation"])
        status(state="preparing", stage=prep.stage, strain=sim.strain, pressure=sim.pressure,
               packing_fraction=sim.packing_fraction)
    else:
        status(state="preparing", stage="start", strain=0.0)
        if progress:
            start = "random start" if scene.prepare.start_from is None else f"from {scene.prepare.start_from}"
            sys.stderr.write(f"preparing {scene.system.dim}D N = {scene.system.n}: {start} ...\n")
        sim, prep = _start_from(scene, out / scene.prepare.start_from) if scene.prepare.start_from is not None else _start_random(scene)
    wall, last = scene.run.checkpoint_seconds, time.monotonic()
    hook = os.environ.get("ASM_RS_TEST_SIGNAL_AT", "")  # test hook: "KILL:prep3" kills at the 3rd save
    saves = 0

    def save(prep: _Preparation) -> None:
        _save_state(path, sim, {"preparation": prep.to_dict()})
        status(state="preparing", stage=prep.stage, strain=sim.strain, pressure=sim.pressure,
               packing_fraction=sim.packing_fraction)

    def on_chunk(prep: _Preparation) -> None:
        nonlocal last, saves
        if wall is not None and prep.stage != "done" and time.monotonic() - last >= wall:
            save(prep)
            last, saves = time.monotonic(), saves + 1
            if hook.startswith("KILL:prep") and saves >= int(hook[9:]):
                os.kill(os.getpid(), signal.SIGKILL)

    try:
        sim._finish(prep, progress, on_chunk)
    except KeyboardInterrupt:
        save(prep)
        raise
    path.unlink(missing_ok=True)
    return sim


def _hand_over(sim: Simulation, scene: Scene) -> Simulation:
    """From an equilibration by fixed steps (``prepare.equilibration_integrator``) to the
    scene's exact events, with the scene's solver policy: the projection onto touching and
    the exact LCP."""
    if scene.exact_events and not sim.exact_events:
        sim.to_exact(scene.accuracy.solver or "pcg")
        sim.reset_log()
    return sim.set_observe() if sim.exact_events else sim


#: samples per window of the stationarity test
STATIONARY_SAMPLES = 50


def _equilibrate_stationary(sim: Simulation, scene: Scene, out: Path, status: Any, progress: bool,
                            meta: dict[str, Any] | None) -> None:
    """Shears until :func:`analysis.stationarity_test` passes on the last two windows of
    ``prepare.stationary_window`` (or gives up at ``prepare.stationary_max_strain``), testing
    after each window. After a failed test the window grows by √2 and the next test comes one
    (new) window later: a fluctuation slower than the windows, which their autocorrelation
    cannot see, fails the test as a drift would, and the windows grow until they average it,
    while the last two windows leave the first ~40 % of the stage (a transient) behind them
    (doubling would keep the windows over the whole stage, its transient included). A drift
    fails at every length. It records the outcome as ``stationarity`` in ``status.json``, and
    with ``run.checkpoint_seconds`` saves ``equilibration.npz`` (the state and the samples) so
    that a killed stage resumes bit for bit."""
    import polars as pl

    from .analysis import STATIONARY_COLUMNS, stationarity_test

    pr = scene.prepare
    if meta is not None:
        series, window, start, tests = meta["series"], meta["window"], meta["start"], meta["tests"]
    else:
        p = scene.ensemble.pressure or sim.pressure
        window = pr.stationary_window or (5.0 / p if p > 0 else 0.05)
        series, start, tests = {k: [] for k in ("strain", *STATIONARY_COLUMNS)}, sim.strain, []
    spacing = (meta or {}).get("spacing", window / STATIONARY_SAMPLES)
    limit = pr.stationary_max_strain if pr.stationary_max_strain is not None else math.inf
    wall, last = scene.run.checkpoint_seconds, time.monotonic()
    sim.set_observe(response_every=0, pre_state_every=0, fields_every=0)
    hook = os.environ.get("ASM_RS_TEST_SIGNAL_AT", "")  # test hook: "KILL:st3" kills at the 3rd save
    saves, reported = 0, 0.0

    def last_test() -> dict[str, Any]:
        return _strict_json(tests[-1] if tests else {})

    def report() -> None:
        nonlocal reported
        reported = time.monotonic()
        status(state="equilibrating", stage="stationary", strain=0.0, equilibration_strain=sim.strain - start,
               window=window, tests=len(tests), last_test=last_test())

    def save() -> None:
        _save_state(out / "equilibration.npz", sim, {"stage": "stationary", "series": series, "window": window,
                                                     "spacing": spacing, "start": start, "tests": tests})
        report()

    def record(passed: bool) -> None:
        t = last_test()
        status(state="equilibrating", stage="stationary", strain=0.0, equilibration_strain=sim.strain - start,
               stationarity={"passed": passed, "strain": sim.strain - start, "window": t.get("each_window", window), "tests": len(tests),
                             "decorrelation_strain": t.get("decorrelation_strain"), "last_test": t})

    def show(final: bool) -> None:
        if progress:
            done = sim.strain - start
            worst = max((v for k, v in (tests[-1] if tests else {}).items() if k.endswith(("_difference", "_trend"))),
                        default=math.nan)
            progress_line(min(done / limit, 1.0) if math.isfinite(limit) else 0.0,
                          f"equilibrating to stationarity: strain {done:.4g}, window {window:.3g}, "
                          f"{len(tests)} tests, worst {worst:.2f} SE", final)

    report()
    try:
        while True:
            show(False)
            if sim.strain - start >= limit:
                record(False)
                break
            sim.run(spacing)
            sim._sim.event_columns(take=True)  # discarded: no table built
            sim.canonicalize()
            row = _state_row(sim)
            for k in series:
                series[k].append(float(row[k][0].as_py()))
            if time.monotonic() - reported >= 30.0:  # the strain for `asm-rs info` and the sweep's line
                report()
            since = sim.strain - start - (tests[-1]["at"] if tests else 0.0)
            if sim.strain - start >= 2 * window * (1 - 1e-9) and since >= window * (1 - 1e-9):
                s = np.asarray(series["strain"])
                recent = s >= s[-1] - 2 * window * (1 + 1e-9)
                t = stationarity_test(pl.DataFrame({k: np.asarray(v)[recent] for k, v in series.items()}),
                                      tolerance=pr.stationary_tolerance, factor=pr.stationary_factor).to_pylist()[0]
                tests.append({**t, "at": sim.strain - start, "each_window": window})
                if t["passed"]:
                    record(True)
                    break
                window *= math.sqrt(2.0)  # the windows grow until they hold the slowest fluctuations
                report()
            if wall is not None and time.monotonic() - last >= wall:
                save()
                last, saves = time.monotonic(), saves + 1
                if hook.startswith("KILL:st") and saves >= int(hook[7:]):
                    os.kill(os.getpid(), signal.SIGKILL)
    except KeyboardInterrupt:
        sim._sim.event_columns(take=True)
        save()
        raise
    show(True)
    # the samples the test saw, strain from the stage's start (the equilibration curve)
    samples = pa.table({k: pa.array(v, pa.float64()) for k, v in series.items()})
    samples = samples.set_column(0, "strain", pc.subtract(samples["strain"], start))
    _write_atomic(out / "stationarity.parquet", lambda p: pq.write_table(samples, p))
    (out / "equilibration.npz").unlink(missing_ok=True)


def _equilibrate(sim: Simulation, scene: Scene, out: Path, done: int, status: Any, progress: bool = False) -> None:
    """Shears until ``prepare.equilibration_collisions`` collisions (``done`` of them before a
    resume), then restarts the log. It stops at every ``run.chunk`` like a run, canonicalised,
    and with ``run.checkpoint_seconds`` saves ``equilibration.npz`` there, so that a killed
    equilibration resumes bit for bit (an interrupted one saves where Ctrl-C stopped it)."""
    n = scene.prepare.equilibration_collisions or 0
    wall, last = scene.run.checkpoint_seconds, time.monotonic()
    sim.set_observe(response_every=0, pre_state_every=0, fields_every=0)
    c0 = sim.stats()["collisions"] - done
    hook = os.environ.get("ASM_RS_TEST_SIGNAL_AT", "")  # test hook: "KILL:eq100" kills after 100

    def save() -> int:
        done = sim.stats()["collisions"] - c0
        _save_state(out / "equilibration.npz", sim, {"stage": "collisions", "equilibrated": done})
        status(state="equilibrating", strain=0.0, collisions=done)
        return done

    t0, d0 = time.monotonic(), done
    try:
        while (done := sim.stats()["collisions"] - c0) < n:
            if progress:
                rate = (done - d0) / (time.monotonic() - t0) if done > d0 else math.nan
                progress_line(done / n, f"equilibrating: {done}/{n} collisions, {mmss((n - done) / rate)} left", False)
            sim.run(scene.run.chunk)
            sim._sim.event_columns(take=True)  # discarded: no table built
            sim.canonicalize()
            if wall is not None and time.monotonic() - last >= wall:
                done = save()
                last = time.monotonic()
                if hook.startswith("KILL:eq") and done >= int(hook[7:]):
                    os.kill(os.getpid(), signal.SIGKILL)
    except KeyboardInterrupt:
        sim._sim.event_columns(take=True)
        save()
        raise
    sim.reset_log()
    (out / "equilibration.npz").unlink(missing_ok=True)


def _start_random(scene: Scene) -> tuple[Simulation, _Preparation]:
    s, e = scene.system, scene.ensemble
    acc = dict(vars(scene.accuracy))
    if scene.prepare.equilibration_integrator == "steps":
        acc["integrator"] = "steps"
    sim, prep = Simulation._start(
        dim=s.dim,
        n=s.n,
        pressure=e.pressure if e.kind == "pressure" else None,
        phi=e.phi if e.kind == "volume" else None,
        sizes=s.sizes,
        size_ratio=s.size_ratio,
        seed=s.seed,
        max_compression_rate=e.max_compression_rate,
        equilibration_strain=scene.prepare.equilibration_strain,
        start=scene.prepare.start,
        accuracy=acc,  # type: ignore[arg-type]
        solver=None,
    )
    if s.model == "soft":
        sim._sim.set_model("soft", s.stiffness)
    return sim, prep


def _start_from(scene: Scene, src: Path) -> tuple[Simulation, _Preparation]:
    """The final state of the run in ``src`` at this scene's accuracy (by fixed steps with
    ``prepare.equilibration_integrator = "steps"``), and its way to this scene's pressure."""
    where = f"scene.prepare.start_from = {scene.prepare.start_from!r}"
    status = json.loads((src / "status.json").read_text()) if (src / "status.json").is_file() else {}
    if status.get("state") != "done" or not (src / "checkpoint.npz").is_file():
        raise InputError(f"invalid {where}: {str(src)!r} holds no finished run; allowed is the folder of a finished run")
    other = Scene.load(src / "scene.toml")
    if other.system != scene.system:
        raise InputError(f"invalid {where}: its system {other.system} differs from {scene.system}; allowed is a run of the same system")
    e = scene.ensemble
    if e.kind != "pressure" or e.pressure is None:
        raise InputError(f"invalid {where}: allowed only at constant pressure (scene.ensemble.kind = \"pressure\")")
    sim, _ = _load_checkpoint(src)
    state = sim.save_state()
    acc = dict(vars(scene.accuracy))
    if scene.prepare.equilibration_integrator == "steps":  # as from random: _hand_over ends it
        acc["integrator"] = "steps"
    state["accuracy"] = [acc[k] for k in ("max_step", "max_displacement", "event_tol", "force_tol", "projection_tol", "skin", "solver_tol", "trajectory_tol", "step")]
    state["solver"] = acc["solver"] or "pcg"
    state["integrator"] = acc["integrator"]
    sim = Simulation.restore(state)
    sim.set_observe(response_every=0)
    prep = sim._start_from(pressure=e.pressure, max_compression_rate=e.max_compression_rate,
                           equilibration_strain=scene.prepare.equilibration_strain)
    return sim, prep


def table_dir(out: str | Path, table: str) -> Path:
    """Where the run folder ``out`` keeps ``table``: ``out/table``, or for a run of a sweep the
    partition of the sweep's dataset that ``out/tables.json`` names."""
    out = Path(out)
    link = out / "tables.json"
    if link.is_file():
        d = json.loads(link.read_text())
        return out / d["root"] / table / d["partition"]
    return out / table


def run_scene(
    scene: Scene | str | Path | None,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = False,
    tables: tuple[str, str] | None = None,
) -> Path:
    """Runs ``scene`` into the run folder ``out`` and returns its path.

    With ``resume=True`` the scene is read from ``out`` (``scene`` may be None) and the run
    continues from its last checkpoint; a finished run is left as it is. Ctrl-C (SIGINT) stops
    at the next stop, flushes every table and checkpoints, so that ``resume`` continues it. An
    engine error flushes what was written, records the error in ``status.json`` and is raised.
    ``tables = (root, partition)``, for sweeps, writes each table to
    ``out/root/<table>/partition`` (root relative to ``out``) instead of ``out/<table>``.
    """
    out = Path(out)
    if resume:
        if not out.is_dir():
            raise InputError(f"invalid run folder = {str(out)!r}: it does not exist; allowed is a folder made by a run")
        if not (out / "scene.toml").is_file():
            raise InputError(f"invalid run folder = {str(out)!r}: no scene.toml there; allowed is a folder made by a run")
        scene = Scene.load(out / "scene.toml")
    else:
        if scene is None:
            raise InputError("invalid scene = None: allowed is a Scene or the path of a TOML scene")
        if not isinstance(scene, Scene):
            scene = Scene.load(scene)
        if out.exists() and any(out.iterdir()):
            raise InputError(
                f"invalid out = {str(out)!r}: the folder exists and is not empty; allowed is a new or "
                "empty folder (or resume=True, asm-rs run --resume DIR, to continue the run in it)"
            )
        out.mkdir(parents=True, exist_ok=True)
        if tables is not None:
            (out / "tables.json").write_text(json.dumps({"root": str(tables[0]), "partition": str(tables[1])}))
        (out / "scene.toml").write_text(scene.to_toml(), encoding="utf-8")
    assert isinstance(scene, Scene)

    # wall and CPU time spent on the run, summed over its resumes (the CPU time is what it
    # cost when it shared its core, or was paused)
    t_start, c_start, wall0, cpu0 = time.monotonic(), time.process_time(), 0.0, 0.0

    def status(**kw: Any) -> None:
        _status(out, wall_seconds=round(wall0 + time.monotonic() - t_start, 3),
                cpu_seconds=round(cpu0 + time.process_time() - c_start, 3), **kw)

    def spent(st: dict[str, Any]) -> tuple[float, float]:
        """The times an earlier status recorded, taken out of it (a status written before
        the CPU time was recorded: its wall time)."""
        wall = float(st.pop("wall_seconds", 0.0))
        return wall, float(st.pop("cpu_seconds", wall))

    if resume and (out / "checkpoint.npz").is_file():
        st = json.loads((out / "status.json").read_text())
        if st.get("state") == "done" and finished(scene, st):
            if progress:
                sys.stderr.write(f"the run in {out} is done (strain {st.get('strain', 0.0):.6g}); nothing to resume\n")
            return out
        sim, meta = _load_checkpoint(out)
        run = _Run(scene, out, sim, meta["parts"], meta)
        for table in run.tables.values():
            table.truncate()
        run.read_series()
        wall0, cpu0 = spent(st)
        status(**{**st, "resumes": [*st.get("resumes", []), sim.strain]})
    else:
        for name in TABLES:
            shutil.rmtree(table_dir(out, name), ignore_errors=True)
        if resume and (out / "status.json").is_file():
            wall0, cpu0 = spent(json.loads((out / "status.json").read_text()))
        try:
            eq: dict[str, Any] = {}  # where a killed equilibration stopped
            if resume and (out / "equilibration.npz").is_file():
                sim, eq = _load_checkpoint(out, "equilibration.npz")
                eq.setdefault("stage", "collisions")
                st = json.loads((out / "status.json").read_text())
                spent(st)
                at = eq.get("equilibrated", sim.strain - eq.get("start", 0.0))
                status(**{**st, "equilibration_resumes": [*st.get("equilibration_resumes", []), at]})
            else:
                sim = _prepare(scene, out, status, progress, resume)
            if scene.prepare.equilibration == "stationary" and eq.get("stage") != "collisions":
                _equilibrate_stationary(sim, scene, out, status, progress, eq or None)
            sim = _hand_over(sim, scene)
            _equilibrate(sim, scene, out, int(eq.get("equilibrated", 0)), status, progress)
        except KeyboardInterrupt:
            st = json.loads((out / "status.json").read_text())
            spent(st)
            phase = st.get("phase") if st.get("state") in ("interrupted", "failed") else st.get("state")
            status(**{**st, "state": "interrupted", "phase": phase or "preparing"})
            if progress:
                sys.stderr.write(f"\ninterrupted while {phase or 'preparing'}; resume with asm-rs run --resume {out}\n")
            return out
        except AsmError as e:
            st = json.loads((out / "status.json").read_text())
            spent(st)
            phase = st.get("phase") if st.get("state") in ("interrupted", "failed") else st.get("state")
            status(**{**st, "state": "failed", "phase": phase or "preparing", "error": f"{type(e).__name__}: {e}"})
            raise
        run = _Run(scene, out, sim, {}, {})
        sim.canonicalize()
        run.at_stop(0.0)
        run.checkpoint()

    wall, last_checkpoint = scene.run.checkpoint_seconds, time.monotonic()
    bar = _Progress(scene.run.strain, progress, ev0=sim.n_events, strain0=sim.strain, collisions=scene.run.collisions, run=run)
    interrupted = False

    in_engine = False

    def on_sigint(signum: int, frame: Any) -> None:
        # between engine calls: stop at the next stop; inside one (the engine runs the handlers
        # every 50 ms): stop it now, so that Ctrl-C takes effect within a second
        nonlocal interrupted
        interrupted = True
        if in_engine:
            raise KeyboardInterrupt

    old = signal.signal(signal.SIGINT, on_sigint) if _main_thread() else None
    # test hook: "KILL:0.17" or "INT:0.12" sends that signal to this process at that strain
    # of a new run (not of a resumed one)
    hook = os.environ.get("ASM_RS_TEST_SIGNAL_AT") if not resume else None
    hook_sig, hook_at = (hook.split(":") if hook else ("", "inf"))
    try:
        status(state="running", strain=sim.strain)
        for t in run.stops():
            try:
                in_engine = True
                sim.run_to(t)
            except KeyboardInterrupt:
                pass
            except AsmError as e:
                run.flush()
                status(state="failed", phase="running", strain=sim.strain, error=f"{type(e).__name__}: {e}", stats=sim.stats())
                raise
            finally:
                in_engine = False
            if sim.strain < t:
                # stopped between stops: its events are kept and the run resumes from here
                sim.canonicalize()
                run._events()
            else:
                run.at_stop(t)
            if t >= float(hook_at):
                os.kill(os.getpid(), getattr(signal, f"SIG{hook_sig}"))
                hook_at = "inf"
            if run.checkpoint_due(t) or interrupted or (wall is not None and time.monotonic() - last_checkpoint >= wall):
                run.checkpoint()
                last_checkpoint = time.monotonic()
                status(state="running", strain=sim.strain, collisions=run.n_collisions, stats=sim.stats(), **run.recorded_stationarity())
            bar.update(sim)
            if interrupted:
                bar.update(sim, final=True)
                status(state="interrupted", strain=sim.strain, stats=sim.stats())
                if progress:
                    sys.stderr.write(f"interrupted at strain {sim.strain:.6g}; resume with asm-rs run --resume {out}\n")
                return out
        bar.update(sim, final=True)
        run.checkpoint()
        status(state="done", strain=sim.strain, collisions=run.n_collisions, stats=sim.stats(), **run.recorded_stationarity())
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    return out


def finished(scene: Scene, st: dict[str, Any]) -> bool:
    """Whether a run with the status ``st`` has all that ``scene`` asks for: a done run whose
    scene now asks for more strain, collisions or a recorded window that passes the test
    (``run.strain``, ``run.collisions``, ``run.stationary`` changed after it ended) resumes."""
    if st.get("state") != "done":
        return False
    r = scene.run
    if float(st.get("strain", 0.0)) >= r.strain * (1 - 1e-12):
        return True
    if r.collisions is not None and int(st.get("collisions", 0)) < r.collisions:
        return False
    if r.stationary:
        return bool((st.get("recorded_stationarity") or {}).get("passed"))
    return r.collisions is not None


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def read_table(out: str | Path, table: str) -> pa.Table:
    """One table of a run folder as a pyarrow Table (for polars: ``polars.from_arrow``, or
    ``polars.read_parquet(out/table)`` directly)."""
    if table not in TABLES:
        raise InputError(f"invalid table = {table!r}: allowed is one of {', '.join(TABLES)}")
    path = table_dir(out, table)
    if not path.is_dir():
        raise InputError(f"invalid table = {table!r}: the run in {str(out)!r} did not record it")
    return pq.read_table(path)


def info(out: str | Path) -> dict[str, Any]:
    """A summary of a run folder: scene, status and the rows of every table."""
    out = Path(out)
    if not (out / "scene.toml").is_file():
        raise InputError(f"invalid run folder = {str(out)!r}: no scene.toml there; allowed is a folder made by a run")
    scene = Scene.load(out / "scene.toml")
    status = json.loads((out / "status.json").read_text()) if (out / "status.json").is_file() else {}
    rows = {}
    for name in TABLES:
        d = table_dir(out, name)
        if d.is_dir():
            rows[name] = sum(pq.ParquetFile(p).metadata.num_rows for p in sorted(d.glob("part-*.parquet")))
    return {"scene": scene, "status": status, "rows": rows}
