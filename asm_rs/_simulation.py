"""The typed Python face of the engine."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Literal, TypedDict, cast

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import scipy.sparse as sp

from . import _asm_rs
from ._events import event_table
from ._progress import PrepareProgress, print_progress
from .errors import InputError

__all__ = ["Simulation", "Accuracy"]

Ensemble = Literal["volume", "pressure"]
Sizes = Literal["monodisperse", "bidisperse", "polydisperse"]
Start = Literal["compression", "near_jamming"]
#: ``progress=`` of a preparation: a bar on stderr (True), nothing (False), or a callable
Progress = bool | Callable[[PrepareProgress], None]


Solver = Literal["refactor", "reuse", "pcg"]
#: exact events, or fixed strain steps of hard contacts (one LCP a step)
Integrator = Literal["events", "steps"]
#: exact hard contacts, or harmonic soft ones of a stiffness (the Durian bubble model)
Model = Literal["hard", "soft"]


Preset = Literal["exact", "balanced", "fast"]


def accuracy_preset(name: Preset) -> Accuracy:
    """The knobs of a named preset: ``"balanced"`` (the default), ``"exact"`` (every tolerance
    near round-off) or ``"fast"`` (looser event and force tolerances); see docs/accuracy.md
    for what each costs and changes."""
    return Accuracy(**_asm_rs.accuracy_preset(name))  # type: ignore[typeddict-item]


def _accuracy(accuracy: Accuracy | Preset | None, solver: Solver | None,
              integrator: Integrator | None = None) -> dict[str, object]:
    base = accuracy_preset(accuracy) if isinstance(accuracy, str) else accuracy
    acc: dict[str, object] = {k: v for k, v in (base or {}).items() if v is not None}
    if solver is not None:
        acc["solver"] = solver
    if integrator is not None:
        acc["integrator"] = integrator
    return acc


def _check_model(model: object, stiffness: object) -> float | None:
    """The stiffness of a valid (model, stiffness) pair: None for "hard"."""
    if model not in ("hard", "soft"):
        raise InputError(f'invalid model = {model!r}: allowed is "hard" or "soft"')
    if model == "hard":
        if stiffness is not None:
            raise InputError(f'invalid stiffness = {stiffness!r}: allowed is None with model="hard"')
        return None
    k = _finite_number(stiffness, "stiffness") if stiffness is not None else math.nan
    if not k > 0:
        raise InputError(f'invalid stiffness = {stiffness!r}: allowed is a finite number > 0 with model="soft"')
    return k


class Accuracy(TypedDict, total=False):
    """Accuracy knobs (units: strain and mean diameters); defaults in the README."""

    max_step: float
    trajectory_tol: float
    max_displacement: float
    event_tol: float
    force_tol: float
    projection_tol: float
    skin: float
    solver_tol: float
    solver: Solver
    integrator: Integrator
    step: float


def _reporter(progress: object) -> Callable[[PrepareProgress], None] | None:
    """What ``progress=`` of a preparation calls after each chunk, if anything."""
    if progress is True:
        return print_progress
    if progress is False or progress is None:
        return None
    if not callable(progress):
        raise InputError(f"invalid progress = {progress!r}: allowed is a bool or a callable")
    return cast(Callable[[PrepareProgress], None], progress)


def _float_array(value: object, field: str, ndim: int) -> npt.NDArray[np.float64]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise InputError(f"invalid {field} dtype = {arr.dtype}: allowed is a real numeric dtype (float64)")
    if arr.ndim != ndim:
        shape = "(N, D) with D = 2 or 3" if ndim == 2 else "(N,)"
        raise InputError(f"invalid {field} shape = {arr.shape}: allowed is {shape}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _finite_number(value: object, field: str) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"invalid {field} = {value!r}: allowed is a finite number") from None
    if not math.isfinite(x):
        raise InputError(f"invalid {field} = {x}: allowed is a finite number")
    return x


class Simulation:
    """N frictionless hard disks (D = 2) or spheres (D = 3) in a viscous solvent under simple
    shear, overdamped, with exact hard contacts (the affine solvent model).

    Units: mean diameter 1, solvent viscosity 1, shear rate 1, so time equals strain. Build one
    with :meth:`from_state` or :meth:`prepare`, then :meth:`run`.
    """

    __slots__ = ("_sim",)

    def __init__(self, _sim: _asm_rs._Simulation) -> None:
        self._sim = _sim

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_state(
        cls,
        positions: npt.ArrayLike,
        radii: npt.ArrayLike,
        box_length: float,
        *,
        lees_edwards_offset: float = 0.0,
        ensemble: Ensemble = "volume",
        pressure: float | None = None,
        max_compression_rate: float = 0.1,
        accuracy: Accuracy | Preset | None = None,
        solver: Solver | None = None,
        integrator: Integrator | None = None,
        model: Model = "hard",
        stiffness: float | None = None,
    ) -> Simulation:
        """An explicit configuration: ``positions`` (N, D) float64 with D = 2 or 3, ``radii``
        (N,), a periodic box of side ``box_length`` with Lees–Edwards offset (the image one box
        up in y sits at x + offset). Touching pairs (|gap| ≤ 1e-9 diameters) start in contact.
        ``ensemble="pressure"`` needs ``pressure`` (the target p*). ``accuracy`` is a
        dict of knobs or a preset name (:func:`accuracy_preset`). ``solver`` (or
        ``accuracy["solver"]``) picks how the solves with N are done: ``"pcg"`` (default),
        ``"reuse"`` or ``"refactor"``; see docs/algorithm.md.

        ``integrator="steps"`` (or ``accuracy["integrator"]``) integrates by fixed strain
        steps ``accuracy["step"]`` of hard contacts, one LCP a step, instead of exact events;
        ``model="soft"`` with ``stiffness=k`` replaces the hard contacts by harmonic ones
        (force k·overlap), started from this state's overlaps (none: unloaded). Neither
        locates collisions, so neither has per-collision observables (docs/accuracy.md, "Three
        methods")."""
        k = _check_model(model, stiffness)
        pos = _float_array(positions, "positions", 2)
        if pos.shape[1] not in (2, 3):
            raise InputError(f"invalid positions shape = {pos.shape}: allowed is (N, 2) or (N, 3)")
        rad = _float_array(radii, "radii", 1)
        if rad.shape[0] != pos.shape[0]:
            raise InputError(
                f"invalid radii length = {rad.shape[0]}: allowed is {pos.shape[0]}, one per particle"
            )
        box = _finite_number(box_length, "box_length")
        off = _finite_number(lees_edwards_offset, "lees_edwards_offset")
        p = None if pressure is None else _finite_number(pressure, "pressure")
        rate = _finite_number(max_compression_rate, "max_compression_rate")
        sim = cls(
            _asm_rs._Simulation.from_state(pos, rad, box, off, ensemble, p, rate,
                                           _accuracy(accuracy, solver, integrator))
        )
        if k is not None:
            sim._sim.set_model("soft", k)
        return sim

    @classmethod
    def prepare(
        cls,
        *,
        dim: Literal[2, 3],
        n: int,
        pressure: float | None = None,
        phi: float | None = None,
        sizes: Sizes = "bidisperse",
        size_ratio: float = 1.4,
        seed: int,
        max_compression_rate: float = 0.1,
        equilibration_strain: float = 1.0,
        start: Start = "compression",
        accuracy: Accuracy | Preset | None = None,
        solver: Solver | None = None,
        integrator: Integrator | None = None,
        model: Model = "hard",
        stiffness: float | None = None,
        progress: Progress = False,
    ) -> Simulation:
        """A sheared steady state prepared from a seeded random start (a packing without
        overlaps below jamming, relaxed by FIRE on soft overlaps; random sequential addition
        for a dilute ``phi``): compressed under shear at a bounded rate to ``pressure`` (the
        run then stays at constant pressure) or to ``phi`` (then constant volume), then
        sheared by ``equilibration_strain``. The result has strain 0 and an empty event log.
        Same seed and build give the same state.

        ``start="near_jamming"`` (pressure targets): the soft packing is first compressed
        towards jamming by FIRE and its pairs within 0.01 diameters of touching are closed
        by projection, so that they start as contacts instead of closing one collision at a
        time (3D N = 2000: p = 100 in 220 s instead of 27 min, p = 1000 in 216 s instead of
        hours). That state is not the one
        compressed to the same pressure, so the equilibration approaches the steady state
        from another side. A target below this start's pressure falls back on the
        compression.

        ``progress=True`` draws a bar on stderr (stage, p or φ against the target, time
        left while equilibrating); a callable instead gets a :class:`PrepareProgress` after
        every chunk of 0.01 strain. Ctrl-C stops the preparation within a step (or 1000
        FIRE iterations of the start) and raises ``KeyboardInterrupt``.

        ``integrator`` and ``model``/``stiffness`` as in :meth:`from_state`: the compression
        and the equilibration then run by that method from the random start's exact state."""
        _reporter(progress)  # a bad progress fails before the work, not after
        k = _check_model(model, stiffness)
        sim, prep = cls._start(dim=dim, n=n, pressure=pressure, phi=phi, sizes=sizes, size_ratio=size_ratio,
                               seed=seed, max_compression_rate=max_compression_rate,
                               equilibration_strain=equilibration_strain, start=start,
                               accuracy=_accuracy(accuracy, solver, integrator),  # type: ignore[arg-type]
                               solver=None)
        if k is not None:
            sim._sim.set_model("soft", k)
        sim._finish(prep, progress)
        return sim.set_observe() if sim.exact_events else sim

    @classmethod
    def _start(
        cls,
        *,
        dim: Literal[2, 3],
        n: int,
        pressure: float | None,
        phi: float | None,
        sizes: Sizes,
        size_ratio: float,
        seed: int,
        max_compression_rate: float,
        equilibration_strain: float,
        start: Start,
        accuracy: Accuracy | Preset | None,
        solver: Solver | None,
    ) -> tuple[Simulation, _asm_rs._Preparation]:
        """The start of :meth:`prepare` and what finishes it (see :meth:`_finish`)."""
        if dim not in (2, 3):
            raise InputError(f"invalid dim = {dim!r}: allowed is 2 or 3")
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 2:
            raise InputError(f"invalid n = {n!r}: allowed is an integer >= 2")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < 2**64:
            raise InputError(f"invalid seed = {seed!r}: allowed is an integer in [0, 2**64)")
        p = None if pressure is None else _finite_number(pressure, "pressure")
        f = None if phi is None else _finite_number(phi, "phi")
        if (p is None) == (f is None):
            raise InputError(f"invalid pressure/phi = {pressure!r}/{phi!r}: allowed is exactly one of pressure and phi")
        sim, prep = _asm_rs._Simulation.start(
            int(dim),
            int(n),
            p,
            f,
            sizes,
            _finite_number(size_ratio, "size_ratio"),
            int(seed),
            _finite_number(max_compression_rate, "max_compression_rate"),
            _finite_number(equilibration_strain, "equilibration_strain"),
            start,
            _accuracy(accuracy, solver),
        )
        return cls(sim), prep

    def _finish(self, prep: _asm_rs._Preparation, progress: Progress,
                on_chunk: Callable[[_asm_rs._Preparation], None] | None = None) -> None:
        """Advances the preparation ``prep`` chunk by chunk to its end, reporting to
        ``progress`` and calling ``on_chunk`` (a checkpoint) after each."""
        report = _reporter(progress)
        t0 = time.monotonic()
        t_eq = (math.nan, 0.0)  # (wall time, strain) at which the equilibration began
        while prep.stage != "done":
            stage = self._sim.advance(prep)
            if on_chunk is not None:
                on_chunk(prep)
            if report is None:
                continue
            now = time.monotonic()
            at = prep.compressed_at
            if at is not None and math.isnan(t_eq[0]):
                t_eq = (now, self.strain)
            eq = prep.equilibration_strain
            done = 1.0 if stage == "done" else (0.0 if at is None else min(1.0, (self.strain - at) / eq) if eq > 0 else 1.0)
            rate = (self.strain - t_eq[1]) / (now - t_eq[0]) if now > t_eq[0] else math.nan
            left = 0.0 if stage == "done" else (at + eq - self.strain) / rate if at is not None and rate > 0 else math.nan
            report(PrepareProgress(stage=stage, strain=self.strain if stage != "done" else math.nan,
                                   pressure=self.pressure, packing_fraction=self.packing_fraction,
                                   target=prep.target, equilibrated=done, elapsed=now - t0, eta=left))

    def prepare_from(
        self, *, pressure: float, max_compression_rate: float = 0.1, equilibration_strain: float = 1.0,
        progress: Progress = False,
    ) -> Simulation:
        """Brings this constant-pressure state to another ``pressure``: compressed under shear
        at most at ``max_compression_rate`` until the target is reached (or dilated), then
        sheared by ``equilibration_strain``; the strain restarts at 0 with an empty event log.
        A ladder of pressures prepared this way costs far less near jamming than
        :meth:`prepare` from random for each. ``progress`` as in :meth:`prepare`; Ctrl-C
        stops it within a step. Returns ``self``."""
        if self.ensemble != "pressure":
            raise InputError(f"invalid ensemble = {self.ensemble!r}: allowed is a constant-pressure state")
        _reporter(progress)
        prep = self._start_from(pressure=pressure, max_compression_rate=max_compression_rate,
                                equilibration_strain=equilibration_strain)
        observe = self._sim.observe()
        self._sim.set_observe(0, 0, 0)
        try:
            self._finish(prep, progress)
        finally:
            self._sim.set_observe(*observe)
        return self

    def _start_from(self, *, pressure: float, max_compression_rate: float, equilibration_strain: float) -> _asm_rs._Preparation:
        return self._sim.start_from(
            _finite_number(pressure, "pressure"),
            _finite_number(max_compression_rate, "max_compression_rate"),
            _finite_number(equilibration_strain, "equilibration_strain"),
        )

    def reset_log(self) -> Simulation:
        """Restarts the strain count at 0 and empties the event log (event ids restart at 0),
        as at the end of a preparation. Returns ``self``."""
        self._sim.reset_log()
        return self

    # ------------------------------------------------------------------ dynamics

    def run(self, strain: float) -> Simulation:
        """Advances by ``strain`` (≥ 0), resolving every collision and opening on the way.
        Returns ``self``. On a :class:`~asm_rs.NumericalError` the state is the last
        consistent one reached."""
        self._sim.run(_finite_number(strain, "strain"))
        return self

    # ------------------------------------------------------------------ state

    @property
    def dim(self) -> int:
        """Spatial dimension D."""
        return self._sim.dim

    @property
    def n(self) -> int:
        """Number of particles."""
        return self._sim.n

    @property
    def strain(self) -> float:
        """Accumulated strain since construction (or since the end of :meth:`prepare`)."""
        return self._sim.strain

    @property
    def positions(self) -> npt.NDArray[np.float64]:
        """(N, D) positions, wrapped into the box [0, L)^D."""
        return self._sim.positions

    @property
    def radii(self) -> npt.NDArray[np.float64]:
        """(N,) radii."""
        return self._sim.radii

    @property
    def box_length(self) -> float:
        """Box side L."""
        return self._sim.box_length

    @property
    def lees_edwards_offset(self) -> float:
        """Lees–Edwards offset δx in [0, L): the image one box up in y sits at x + δx."""
        return self._sim.lees_edwards_offset

    @property
    def contacts(self) -> npt.NDArray[np.int64]:
        """(N_c, 2) contact pairs (i, k), i < k; the normal points from i to the minimum
        image of k."""
        return self._sim.contacts

    @property
    def forces(self) -> npt.NDArray[np.float64]:
        """(N_c,) contact forces (repulsive positive), in the order of :attr:`contacts`. On a
        singular N (states of self-stress) the minimum-norm ones (docs/algorithm.md, "Singular N")."""
        return self._sim.forces

    @property
    def contact_gaps(self) -> npt.NDArray[np.float64]:
        """(N_c,) gaps of the contacts (zero up to the projection tolerance)."""
        return self._sim.contact_gaps

    @property
    def velocities(self) -> npt.NDArray[np.float64]:
        """(N, D) velocities V = V^f + Sᵀf."""
        return self._sim.velocities

    @property
    def nonaffine_velocities(self) -> npt.NDArray[np.float64]:
        """(N, D) non-affine velocities V − V^f = Sᵀf."""
        return self._sim.nonaffine_velocities

    @property
    def pressure(self) -> float:
        """p = ⟨r|f⟩ / (DΩ)."""
        return self._sim.pressure

    @property
    def shear_stress(self) -> float:
        """σ = −⟨γ|f⟩ / Ω."""
        return self._sim.shear_stress

    @property
    def packing_fraction(self) -> float:
        """φ, the volume fraction of the particles."""
        return self._sim.packing_fraction

    @property
    def dilation_rate(self) -> float:
        """κ, the dilation rate of the box per unit strain (0 at constant volume)."""
        return self._sim.dilation_rate

    @property
    def ensemble(self) -> Ensemble:
        """"volume" or "pressure"."""
        return self._sim.ensemble  # type: ignore[return-value]

    @property
    def target_pressure(self) -> float | None:
        """p* at constant pressure, else None."""
        return self._sim.target_pressure

    @property
    def accuracy(self) -> Accuracy:
        """The accuracy knobs in force."""
        return cast(Accuracy, self._sim.accuracy())

    def constraint_matrix(self) -> sp.csr_matrix:
        """S as a (N_c × ND) CSR matrix, rows in the order of :attr:`contacts`: row c holds
        +n_c in k's block and −n_c in i's block."""
        rows, cols, vals = self._sim.constraint_triplets()
        shape = (len(self.forces), self.n * self.dim)
        return sp.csr_matrix((vals, (rows, cols)), shape=shape)

    def events(self) -> pa.Table:
        """One row per event logged so far (see :meth:`reset_log`, :meth:`take_events`), in the
        event schema (``asm_rs._events.EVENT_SCHEMA``; each column defined in
        ``docs/observables.md``): ``id``, ``kind`` ("collision" or "opening"), ``collision``
        (running number of the collisions), ``strain``, the pair ``i``, ``k``; for collisions
        ``v_coll`` (negative: approaching), the linear response ``f_coll``, ``omega_v``,
        ``omega_c``, ``delta_sigma`` and ``singular`` (null where not computed, see
        :meth:`set_observe`; all but ``singular`` null when ``singular``), the contacts it
        opened ``n_opened``, ``open_i``, ``open_k``, ``f_open``, and the state just before it
        (``pressure`` … ``n_contacts``, null unless ``pre_state_every`` asked for it). The
        same columns as a run folder's ``collisions`` table."""
        return self._table(self._sim.event_columns(take=False))

    def take_events(self) -> pa.Table:
        """:meth:`events`, removing them from the log (ids and collision numbers go on
        counting), for writers that stream events out."""
        return self._table(self._sim.event_columns(take=True), taken=True)

    def _table(self, c: dict[str, npt.NDArray[np.generic]], taken: bool = False) -> pa.Table:
        n = int(np.count_nonzero(np.asarray(c["is_collision"], dtype=bool)))
        # the log's collisions so far, less those in this table (taken: already removed)
        first = self._sim.n_collisions - n
        return event_table(c, self.dim, first)

    @property
    def n_events(self) -> int:
        """Events logged since the simulation started (taken or not)."""
        return self._sim.n_events

    def set_observe(self, *, response_every: int = 1, pre_state_every: int = 0, fields_every: int = 0) -> Simulation:
        """What to compute at collisions from now on, each at every k-th collision (0: never):
        the linear response (``f_coll``, ``omega_v``, ``omega_c``, ``delta_sigma``; null in
        :meth:`events` when not computed), the state just before the collision, and the
        response fields Δf, ΔV with the configuration. Unrequested ones cost nothing. Returns
        ``self``."""
        for name, v in (("response_every", response_every), ("pre_state_every", pre_state_every),
                        ("fields_every", fields_every)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise InputError(f"invalid {name} = {v!r}: allowed is an integer >= 0 (0: never)")
        self._sim.set_observe(int(response_every), int(pre_state_every), int(fields_every))
        return self

    def run_to(self, strain: float) -> Simulation:
        """Advances until the accumulated strain reaches ``strain`` (≥ the current strain).
        Returns ``self``."""
        target = _finite_number(strain, "strain")
        if target < self.strain:
            raise InputError(f"invalid strain = {target!r}: below the current strain {self.strain!r}; "
                             "allowed is a strain >= the current one (run_to does not go back)")
        self._sim.run_to(target)
        return self

    @property
    def model(self) -> Model:
        """"hard" or "soft"."""
        return self._sim.model()[0]  # type: ignore[return-value]

    @property
    def stiffness(self) -> float | None:
        """k of a soft model, else None."""
        return self._sim.model()[1]

    @property
    def integrator(self) -> Integrator:
        """"events" or "steps" (a soft model steps whatever this says)."""
        return cast(Integrator, self.accuracy["integrator"])

    @property
    def exact_events(self) -> bool:
        """Whether collisions are located one by one (hard contacts, ``"events"``): only then
        are there per-collision observables."""
        return self.model == "hard" and self.integrator == "events"

    @property
    def max_overlap(self) -> float:
        """The largest overlap −h of a pair (length units; 0 when none overlaps): round-off
        for exact events, what a fixed step's linearisation or a soft contact leaves
        otherwise."""
        return self._sim.overlaps()[0]

    @property
    def mean_overlap(self) -> float:
        """The mean overlap of the overlapping pairs (0 when none overlaps)."""
        return self._sim.overlaps()[1]

    def to_exact(self, solver: Solver = "pcg") -> Simulation:
        """Hands the state over to exact events: its touching and overlapping pairs are
        projected onto touching and the exact LCP solved over them; model "hard",
        integrator "events", the response at every collision and the solver policy
        ``solver`` from then on (a direct "reuse" or "refactor" of the steps would
        refactorise N at every collision). Returns ``self``."""
        self._sim.to_exact(solver)
        return self

    def rattlers(self) -> npt.NDArray[np.bool_]:
        """(N,) rattler flags: particles with fewer than D + 1 contacts, removed recursively."""
        return self._sim.rattlers()

    def canonicalize(self) -> Simulation:
        """Re-solves the forces on the current network and empties the engine's caches, so
        that the rest of the trajectory depends on the physical state alone. Checkpoints are
        taken right after it; a run restored from one continues bit for bit."""
        self._sim.canonicalize()
        return self

    def save_state(self) -> dict[str, object]:
        """The engine state a checkpoint needs (arrays and numbers, exact float64)."""
        return dict(self._sim.save())

    @classmethod
    def restore(cls, state: dict[str, object]) -> Simulation:
        """The simulation saved by :meth:`save_state` (after :meth:`canonicalize`)."""
        return cls(_asm_rs._Simulation.restore(dict(state)))

    def stats(self) -> dict[str, int]:
        """Work counters: collisions, openings, steps, rejected steps, LCP iterations,
        neighbour-list rebuilds, symbolic and numeric factorisations of N, solves, proximal
        steps, the per-collision observables computed (responses, pre_states, fields), and
        the logged collisions whose response does not exist (singular_responses), and the
        force solutions projected onto minimum norm along states of self-stress
        (self_stress_pins)."""
        return dict(self._sim.stats())

    def floor(self) -> dict[str, float]:
        """The floor of a collision's cost on the current contacts, timed on this machine:
        ``contacts``, ``nnz_factor`` (entries of the Cholesky factor of N in the
        nested-dissection order of the default solver), and the seconds of that order, the
        symbolic analysis, one numeric factorisation and one pair of triangular solves
        (``solve_pair_seconds``). Work per collision
        (:meth:`stats`) in these units is what the benchmarks report."""
        return dict(self._sim.floor())

    def __repr__(self) -> str:
        return (
            f"Simulation(dim={self.dim}, n={self.n}, ensemble={self.ensemble!r}, strain={self.strain:.6g}, "
            f"phi={self.packing_fraction:.6g}, p={self.pressure + 0.0:.6g}, contacts={len(self.forces)})"
        )
