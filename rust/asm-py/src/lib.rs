//! Thin pyo3 binding of asm-core: the private module `asm_rs._asm_rs`. The typed Python API
//! lives in the `asm_rs` package; this crate only converts arrays and errors.

use asm_core::{
    Accuracy, AsmError, Integrator, Model, SolverPolicy, BroadPhase, Dim, Ensemble, Event, EventKind, Interrupt, Observe, Preparation, PrepareParams,
    SavedState, Simulation, Sizes, Stage, Start, Stats, Target,
};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};

/// Maps each core error to its own exception class of `asm_rs.errors`.
fn to_pyerr(py: Python<'_>, e: AsmError) -> PyErr {
    let name = match &e {
        AsmError::InvalidInput { .. } => "InputError",
        AsmError::Overlap { .. } => "OverlapError",
        AsmError::PackingFractionUnreachable { .. } | AsmError::BoxTooSmall { .. } => "UnreachableError",
        AsmError::Numerical { .. } => "NumericalError",
        _ => "AsmError",
    };
    let msg = e.to_string();
    match py.import("asm_rs.errors").and_then(|m| m.getattr(name)).and_then(|t| Ok(t.cast_into::<PyType>()?)) {
        Ok(ty) => PyErr::from_type(ty, msg),
        Err(_) => PyRuntimeError::new_err(msg),
    }
}

/// How often a long engine call runs Python's signal handlers.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// An interrupt that runs Python's signal handlers every [`SIGNAL_POLL`] (taking the GIL for
/// that moment): when one raises (Ctrl-C's KeyboardInterrupt), the engine stops at its next
/// step and the exception waits in the slot, to be raised by [`finish`].
fn signal_interrupt() -> (Interrupt, Arc<Mutex<Option<PyErr>>>) {
    let slot: Arc<Mutex<Option<PyErr>>> = Arc::default();
    let (pending, last) = (slot.clone(), Mutex::new(Instant::now()));
    let hook: Interrupt = Arc::new(move || {
        let mut last = last.lock().unwrap();
        if last.elapsed() < SIGNAL_POLL {
            return false;
        }
        *last = Instant::now();
        match Python::attach(|py| py.check_signals()) {
            Ok(()) => false,
            Err(e) => {
                *pending.lock().unwrap() = Some(e);
                true
            }
        }
    });
    (hook, slot)
}

/// The result of an interruptible call as Python sees it: an interrupt raises the exception
/// the signal handler raised.
fn finish<T>(py: Python<'_>, r: asm_core::Result<T>, slot: &Mutex<Option<PyErr>>) -> PyResult<T> {
    r.map_err(|e| match e {
        AsmError::Interrupted { .. } => slot.lock().unwrap().take().unwrap_or_else(|| PyKeyboardInterrupt::new_err(e.to_string())),
        e => to_pyerr(py, e),
    })
}

/// Runs `f` on the engine without the GIL, interruptible by Ctrl-C at its next step.
fn interruptible<T: Send>(py: Python<'_>, sim: &mut Box<dyn AnySim>, f: impl FnOnce(&mut dyn AnySim) -> asm_core::Result<T> + Send) -> PyResult<T> {
    let (hook, slot) = signal_interrupt();
    sim.set_interrupt(Some(hook));
    let r = py.detach(|| f(sim.as_mut()));
    sim.set_interrupt(None);
    finish(py, r, &slot)
}

/// Object-safe view of `Simulation<D>` with flat arrays, so that one Python class serves both
/// dimensions without copying the engine's API per dimension.
trait AnySim: Send + Sync {
    fn dim(&self) -> usize;
    fn run(&mut self, strain: f64) -> asm_core::Result<()>;
    fn sim_n(&self) -> usize;
    fn strain(&self) -> f64;
    fn positions(&self) -> Vec<f64>;
    fn velocities(&self) -> Vec<f64>;
    fn nonaffine(&self) -> Vec<f64>;
    fn radii(&self) -> Vec<f64>;
    fn box_length(&self) -> f64;
    fn offset(&self) -> f64;
    fn contacts(&self) -> Vec<i64>;
    fn forces(&self) -> Vec<f64>;
    fn gaps(&self) -> Vec<f64>;
    fn pressure(&self) -> f64;
    fn shear_stress(&self) -> f64;
    fn packing_fraction(&self) -> f64;
    fn kappa(&self) -> f64;
    fn ensemble(&self) -> Ensemble;
    fn accuracy(&self) -> Accuracy;
    fn triplets(&self) -> Vec<(usize, usize, f64)>;
    fn events(&self) -> &[Event];
    fn take_events(&mut self) -> Vec<Event>;
    fn stats(&self) -> Stats;
    fn floor(&self) -> asm_core::solver::Floor;
    fn run_to(&mut self, target: f64) -> asm_core::Result<()>;
    fn observe(&self) -> Observe;
    fn set_observe(&mut self, o: Observe) -> asm_core::Result<()>;
    fn model(&self) -> Model;
    fn set_model(&mut self, m: Model) -> asm_core::Result<()>;
    fn to_exact(&mut self, solver: SolverPolicy) -> asm_core::Result<()>;
    fn overlaps(&self) -> (f64, f64);
    fn n_events(&self) -> u64;
    fn n_collisions(&self) -> u64;
    fn rattlers(&self) -> Vec<bool>;
    fn canonicalize(&mut self) -> asm_core::Result<()>;
    fn save(&self) -> SavedState;
    fn start_from(&mut self, pressure: f64, max_compression_rate: f64, equilibration_strain: f64) -> asm_core::Result<Preparation>;
    fn advance(&mut self, prep: &mut Preparation) -> asm_core::Result<Stage>;
    fn set_interrupt(&mut self, interrupt: Option<Interrupt>);
    fn reset_log(&mut self);
}

impl<const D: usize> AnySim for Simulation<D>
where
    Dim<D>: BroadPhase,
{
    fn dim(&self) -> usize {
        D
    }
    fn run(&mut self, strain: f64) -> asm_core::Result<()> {
        Simulation::run(self, strain)
    }
    fn sim_n(&self) -> usize {
        self.n()
    }
    fn strain(&self) -> f64 {
        Simulation::strain(self)
    }
    fn positions(&self) -> Vec<f64> {
        Simulation::positions(self).concat()
    }
    fn velocities(&self) -> Vec<f64> {
        Simulation::velocities(self).concat()
    }
    fn nonaffine(&self) -> Vec<f64> {
        self.nonaffine_velocities().concat()
    }
    fn radii(&self) -> Vec<f64> {
        Simulation::radii(self).to_vec()
    }
    fn box_length(&self) -> f64 {
        Simulation::box_length(self)
    }
    fn offset(&self) -> f64 {
        self.lees_edwards_offset()
    }
    fn contacts(&self) -> Vec<i64> {
        Simulation::contacts(self).iter().flat_map(|&(i, k)| [i as i64, k as i64]).collect()
    }
    fn forces(&self) -> Vec<f64> {
        Simulation::forces(self).to_vec()
    }
    fn gaps(&self) -> Vec<f64> {
        self.contact_gaps().to_vec()
    }
    fn pressure(&self) -> f64 {
        Simulation::pressure(self)
    }
    fn shear_stress(&self) -> f64 {
        Simulation::shear_stress(self)
    }
    fn packing_fraction(&self) -> f64 {
        Simulation::packing_fraction(self)
    }
    fn kappa(&self) -> f64 {
        self.dilation_rate()
    }
    fn ensemble(&self) -> Ensemble {
        Simulation::ensemble(self)
    }
    fn accuracy(&self) -> Accuracy {
        Simulation::accuracy(self)
    }
    fn triplets(&self) -> Vec<(usize, usize, f64)> {
        self.constraint_triplets()
    }
    fn events(&self) -> &[Event] {
        Simulation::events(self)
    }
    fn take_events(&mut self) -> Vec<Event> {
        Simulation::take_events(self)
    }
    fn stats(&self) -> Stats {
        Simulation::stats(self)
    }
    fn floor(&self) -> asm_core::solver::Floor {
        Simulation::floor(self)
    }
    fn run_to(&mut self, target: f64) -> asm_core::Result<()> {
        Simulation::run_to(self, target)
    }
    fn observe(&self) -> Observe {
        Simulation::observe(self)
    }
    fn set_observe(&mut self, o: Observe) -> asm_core::Result<()> {
        Simulation::set_observe(self, o)
    }
    fn model(&self) -> Model {
        Simulation::model(self)
    }
    fn set_model(&mut self, m: Model) -> asm_core::Result<()> {
        Simulation::set_model(self, m)
    }
    fn to_exact(&mut self, solver: SolverPolicy) -> asm_core::Result<()> {
        Simulation::to_exact(self, solver)
    }
    fn overlaps(&self) -> (f64, f64) {
        Simulation::overlaps(self)
    }
    fn n_events(&self) -> u64 {
        Simulation::n_events(self)
    }
    fn n_collisions(&self) -> u64 {
        Simulation::n_collisions(self)
    }
    fn rattlers(&self) -> Vec<bool> {
        Simulation::rattlers(self)
    }
    fn canonicalize(&mut self) -> asm_core::Result<()> {
        Simulation::canonicalize(self)
    }
    fn save(&self) -> SavedState {
        Simulation::save(self)
    }
    fn start_from(&mut self, pressure: f64, max_compression_rate: f64, equilibration_strain: f64) -> asm_core::Result<Preparation> {
        asm_core::start_from(self, pressure, max_compression_rate, equilibration_strain)
    }
    fn advance(&mut self, prep: &mut Preparation) -> asm_core::Result<Stage> {
        prep.advance(self)
    }
    fn set_interrupt(&mut self, interrupt: Option<Interrupt>) {
        Simulation::set_interrupt(self, interrupt)
    }
    fn reset_log(&mut self) {
        Simulation::reset_log(self)
    }
}

fn ensemble_of(ensemble: &str, pressure: Option<f64>, max_compression_rate: f64) -> Result<Ensemble, AsmError> {
    match (ensemble, pressure) {
        ("volume", None) => Ok(Ensemble::Volume),
        ("volume", Some(p)) => Err(AsmError::invalid("pressure", p, "None when ensemble=\"volume\"")),
        ("pressure", Some(target)) => Ok(Ensemble::Pressure { target, max_compression_rate }),
        ("pressure", None) => Err(AsmError::invalid("pressure", "None", "a finite number > 0 when ensemble=\"pressure\"")),
        (other, _) => Err(AsmError::invalid("ensemble", format!("{other:?}"), "\"volume\" or \"pressure\"")),
    }
}

const SOLVERS: &str = "\"refactor\", \"reuse\" or \"pcg\"";

fn accuracy_of(acc: Option<&Bound<'_, PyDict>>) -> PyResult<Accuracy> {
    let mut a = Accuracy::default();
    if let Some(d) = acc {
        for (k, v) in d.iter() {
            let py = d.py();
            let key: String = k
                .extract()
                .map_err(|_| to_pyerr(py, AsmError::invalid("accuracy key", format!("{k}"), "a string")))?;
            if key == "solver" {
                let name: String = v
                    .extract()
                    .map_err(|_| to_pyerr(py, AsmError::invalid("solver", format!("{v}"), SOLVERS)))?;
                a.solver = SolverPolicy::from_name(&name)
                    .ok_or_else(|| to_pyerr(py, AsmError::invalid("solver", format!("{name:?}"), SOLVERS)))?;
                continue;
            }
            if key == "integrator" {
                let bad = || to_pyerr(py, AsmError::invalid("integrator", format!("{v}"), Integrator::NAMES));
                let name: String = v.extract().map_err(|_| bad())?;
                a.integrator = Integrator::from_name(&name).ok_or_else(bad)?;
                continue;
            }
            let slot = match key.as_str() {
                "max_step" => &mut a.max_step,
                "trajectory_tol" => &mut a.trajectory_tol,
                "max_displacement" => &mut a.max_displacement,
                "event_tol" => &mut a.event_tol,
                "force_tol" => &mut a.force_tol,
                "projection_tol" => &mut a.projection_tol,
                "skin" => &mut a.skin,
                "solver_tol" => &mut a.solver_tol,
                "step" => &mut a.step,
                _ => {
                    return Err(to_pyerr(
                        py,
                        AsmError::invalid(
                            "accuracy",
                            format!("{key:?}"),
                            "keys max_step, trajectory_tol, max_displacement, event_tol, force_tol, projection_tol, skin, solver_tol, solver, integrator, step",
                        ),
                    ))
                }
            };
            *slot = v
                .extract()
                .map_err(|_| to_pyerr(py, AsmError::invalid(&key, format!("{:?}", v.to_string()), "a real number")))?;
        }
    }
    Ok(a)
}

/// The knobs of a named accuracy preset ("exact", "balanced", "fast").
#[pyfunction]
fn accuracy_preset<'py>(py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyDict>> {
    let a = Accuracy::preset(name).ok_or_else(|| {
        to_pyerr(py, AsmError::invalid("accuracy", format!("{name:?}"), "\"exact\", \"balanced\" or \"fast\""))
    })?;
    accuracy_dict(py, a)
}

fn accuracy_dict<'py>(py: Python<'py>, a: Accuracy) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("max_step", a.max_step)?;
    d.set_item("trajectory_tol", a.trajectory_tol)?;
    d.set_item("max_displacement", a.max_displacement)?;
    d.set_item("event_tol", a.event_tol)?;
    d.set_item("force_tol", a.force_tol)?;
    d.set_item("projection_tol", a.projection_tol)?;
    d.set_item("skin", a.skin)?;
    d.set_item("solver_tol", a.solver_tol)?;
    d.set_item("solver", a.solver.name())?;
    d.set_item("integrator", a.integrator.name())?;
    d.set_item("step", a.step)?;
    Ok(d)
}

/// A preparation between its start and its steady state (asm_core::Preparation): its
/// stage, and a dict for checkpoints.
#[pyclass(module = "asm_rs._asm_rs", name = "_Preparation")]
struct PyPreparation {
    inner: Preparation,
}

#[pymethods]
impl PyPreparation {
    /// "compression", "equilibration" or "done".
    #[getter]
    fn stage(&self) -> &'static str {
        self.inner.stage().name()
    }
    /// The target as (kind, value): ("pressure", p*) or ("phi", φ).
    #[getter]
    fn target(&self) -> (&'static str, f64) {
        match self.inner.target {
            Target::Pressure(p) => ("pressure", p),
            Target::PackingFraction(f) => ("phi", f),
        }
    }
    /// Strain of shear at the target after the compression.
    #[getter]
    fn equilibration_strain(&self) -> f64 {
        self.inner.equilibration_strain
    }
    /// Strain at which the compression ended (None while compressing).
    #[getter]
    fn compressed_at(&self) -> Option<f64> {
        self.inner.compressed_at
    }
    /// Everything it holds, for a checkpoint (`from_dict` rebuilds it).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let (kind, value) = self.target();
        d.set_item("target_kind", kind)?;
        d.set_item("target", value)?;
        d.set_item("max_compression_rate", self.inner.max_compression_rate)?;
        d.set_item("give_up", self.inner.give_up)?;
        d.set_item("equilibration_strain", self.inner.equilibration_strain)?;
        d.set_item("compressed_at", self.inner.compressed_at)?;
        d.set_item("done", self.inner.done)?;
        Ok(d)
    }
    #[staticmethod]
    fn from_dict(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Self> {
        let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
            d.get_item(k)?.ok_or_else(|| to_pyerr(py, AsmError::invalid("checkpoint", format!("no {k:?}"), "a dict from _Preparation.to_dict()")))
        };
        let value: f64 = get("target")?.extract()?;
        let target = match get("target_kind")?.extract::<String>()?.as_str() {
            "pressure" => Target::Pressure(value),
            "phi" => Target::PackingFraction(value),
            k => return Err(to_pyerr(py, AsmError::invalid("checkpoint target_kind", format!("{k:?}"), "\"pressure\" or \"phi\""))),
        };
        Ok(PyPreparation {
            inner: Preparation {
                target,
                max_compression_rate: get("max_compression_rate")?.extract()?,
                give_up: get("give_up")?.extract()?,
                equilibration_strain: get("equilibration_strain")?.extract()?,
                compressed_at: get("compressed_at")?.extract()?,
                done: get("done")?.extract()?,
            },
        })
    }
}

/// The compiled engine behind `asm_rs.Simulation` (2D or 3D, chosen at construction).
#[pyclass(module = "asm_rs._asm_rs", name = "_Simulation")]
struct PySimulation {
    inner: Box<dyn AnySim>,
}

fn from_state_dim<const D: usize>(
    pos: &[f64],
    radii: Vec<f64>,
    l: f64,
    off: f64,
    ens: Ensemble,
    acc: Accuracy,
) -> asm_core::Result<Box<dyn AnySim>>
where
    Dim<D>: BroadPhase,
{
    let p: Vec<[f64; D]> = pos.chunks_exact(D).map(|c| c.try_into().unwrap()).collect();
    Ok(Box::new(Simulation::<D>::from_state(p, radii, l, off, ens, acc)?))
}

#[pymethods]
impl PySimulation {
    #[staticmethod]
    #[pyo3(signature = (positions, radii, box_length, lees_edwards_offset, ensemble, pressure, max_compression_rate, accuracy=None))]
    #[allow(clippy::too_many_arguments)]
    fn from_state(
        py: Python<'_>,
        positions: PyReadonlyArray2<'_, f64>,
        radii: PyReadonlyArray1<'_, f64>,
        box_length: f64,
        lees_edwards_offset: f64,
        ensemble: &str,
        pressure: Option<f64>,
        max_compression_rate: f64,
        accuracy: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let shape = positions.as_array().shape().to_vec();
        let pos: Vec<f64> = positions.as_array().iter().cloned().collect();
        let radii: Vec<f64> = radii.as_array().iter().cloned().collect();
        let acc = accuracy_of(accuracy)?;
        let ens = ensemble_of(ensemble, pressure, max_compression_rate).map_err(|e| to_pyerr(py, e))?;
        let r = py.detach(|| match shape[1] {
            2 => from_state_dim::<2>(&pos, radii, box_length, lees_edwards_offset, ens, acc),
            3 => from_state_dim::<3>(&pos, radii, box_length, lees_edwards_offset, ens, acc),
            d => Err(AsmError::invalid("positions", format!("shape (N, {d})"), "shape (N, 2) or (N, 3)")),
        });
        Ok(PySimulation { inner: r.map_err(|e| to_pyerr(py, e))? })
    }

    #[staticmethod]
    #[pyo3(signature = (dim, n, pressure, phi, sizes, size_ratio, seed, max_compression_rate, equilibration_strain, start, accuracy=None))]
    #[allow(clippy::too_many_arguments)]
    /// The start of a preparation (asm_core::start; Ctrl-C stops it) and the
    /// `_Preparation` that finishes it, one `advance` at a time.
    fn start(
        py: Python<'_>,
        dim: usize,
        n: usize,
        pressure: Option<f64>,
        phi: Option<f64>,
        sizes: &str,
        size_ratio: f64,
        seed: u64,
        max_compression_rate: f64,
        equilibration_strain: f64,
        start: &str,
        accuracy: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<(Self, PyPreparation)> {
        let err = |e| to_pyerr(py, e);
        let start = Start::from_name(start).ok_or_else(|| err(AsmError::invalid("start", format!("{start:?}"), "\"compression\" or \"near_jamming\"")))?;
        let target = match (pressure, phi) {
            (Some(p), None) => Target::Pressure(p),
            (None, Some(f)) => Target::PackingFraction(f),
            _ => {
                return Err(err(AsmError::invalid(
                    "pressure/phi",
                    format!("pressure={pressure:?}, phi={phi:?}"),
                    "exactly one of pressure and phi",
                )))
            }
        };
        let sizes = match sizes {
            "monodisperse" => Sizes::Monodisperse,
            "bidisperse" => Sizes::Bidisperse { ratio: size_ratio },
            "polydisperse" => Sizes::Polydisperse { ratio: size_ratio },
            s => {
                return Err(err(AsmError::invalid(
                    "sizes",
                    format!("{s:?}"),
                    "\"monodisperse\", \"bidisperse\" or \"polydisperse\"",
                )))
            }
        };
        let params = PrepareParams {
            n,
            sizes,
            target,
            seed,
            max_compression_rate,
            equilibration_strain,
            start,
            accuracy: accuracy_of(accuracy)?,
        };
        fn go<const D: usize>(p: &PrepareParams, hook: Interrupt) -> asm_core::Result<(Box<dyn AnySim>, Preparation)>
        where
            Dim<D>: BroadPhase,
        {
            let (mut sim, prep) = asm_core::start::<D>(p, Some(hook))?;
            sim.set_interrupt(None);
            Ok((Box::new(sim), prep))
        }
        let (hook, slot) = signal_interrupt();
        let r = py.detach(|| match dim {
            2 => go::<2>(&params, hook),
            3 => go::<3>(&params, hook),
            d => Err(AsmError::invalid("dim", d, "2 or 3")),
        });
        let (inner, prep) = finish(py, r, &slot)?;
        Ok((PySimulation { inner }, PyPreparation { inner: prep }))
    }

    /// Starts bringing this state to another pressure (asm_core::start_from); `advance`
    /// finishes it.
    fn start_from(&mut self, py: Python<'_>, pressure: f64, max_compression_rate: f64, equilibration_strain: f64) -> PyResult<PyPreparation> {
        let inner = &mut self.inner;
        let prep = py.detach(|| inner.start_from(pressure, max_compression_rate, equilibration_strain)).map_err(|e| to_pyerr(py, e))?;
        Ok(PyPreparation { inner: prep })
    }

    /// One chunk of the preparation `prep` (asm_core::Preparation::advance), interruptible by
    /// Ctrl-C; returns the stage it is in afterwards.
    fn advance(&mut self, py: Python<'_>, prep: &mut PyPreparation) -> PyResult<&'static str> {
        let mut p = prep.inner;
        let r = interruptible(py, &mut self.inner, |sim| sim.advance(&mut p));
        prep.inner = p;
        Ok(r?.name())
    }

    /// Restarts the strain count and the event log.
    fn reset_log(&mut self) {
        self.inner.reset_log()
    }

    /// Advances by `strain`, releasing the GIL; Ctrl-C stops it at the next step.
    fn run(&mut self, py: Python<'_>, strain: f64) -> PyResult<()> {
        interruptible(py, &mut self.inner, |sim| sim.run(strain))
    }

    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    #[getter]
    fn n(&self) -> usize {
        self.inner.sim_n()
    }
    #[getter]
    fn strain(&self) -> f64 {
        self.inner.strain()
    }
    #[getter]
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        flat2(py, self.inner.positions(), self.inner.dim())
    }
    #[getter]
    fn velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        flat2(py, self.inner.velocities(), self.inner.dim())
    }
    #[getter]
    fn nonaffine_velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        flat2(py, self.inner.nonaffine(), self.inner.dim())
    }
    #[getter]
    fn radii<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.inner.radii())
    }
    #[getter]
    fn box_length(&self) -> f64 {
        self.inner.box_length()
    }
    #[getter]
    fn lees_edwards_offset(&self) -> f64 {
        self.inner.offset()
    }
    #[getter]
    fn contacts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        Ok(PyArray1::from_vec(py, self.inner.contacts()).reshape([self.inner.forces().len(), 2])?.into_any())
    }
    #[getter]
    fn forces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.inner.forces())
    }
    #[getter]
    fn contact_gaps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, self.inner.gaps())
    }
    #[getter]
    fn pressure(&self) -> f64 {
        self.inner.pressure()
    }
    #[getter]
    fn shear_stress(&self) -> f64 {
        self.inner.shear_stress()
    }
    #[getter]
    fn packing_fraction(&self) -> f64 {
        self.inner.packing_fraction()
    }
    #[getter]
    fn dilation_rate(&self) -> f64 {
        self.inner.kappa()
    }
    #[getter]
    fn ensemble(&self) -> &'static str {
        match self.inner.ensemble() {
            Ensemble::Pressure { .. } => "pressure",
            _ => "volume",
        }
    }
    #[getter]
    fn target_pressure(&self) -> Option<f64> {
        match self.inner.ensemble() {
            Ensemble::Pressure { target, .. } => Some(target),
            _ => None,
        }
    }
    #[getter]
    fn max_compression_rate(&self) -> Option<f64> {
        match self.inner.ensemble() {
            Ensemble::Pressure { max_compression_rate, .. } => Some(max_compression_rate),
            _ => None,
        }
    }
    /// Accuracy knobs as a dict.
    fn accuracy<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        accuracy_dict(py, self.inner.accuracy())
    }
    /// (rows, cols, values) of S.
    fn constraint_triplets<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>) {
        let t = self.inner.triplets();
        (
            PyArray1::from_vec(py, t.iter().map(|x| x.0 as i64).collect()),
            PyArray1::from_vec(py, t.iter().map(|x| x.1 as i64).collect()),
            PyArray1::from_vec(py, t.iter().map(|x| x.2).collect()),
        )
    }
    /// Event columns as a dict of NumPy arrays (NaN where a column does not apply); with
    /// `take`, the events leave the simulation (their ids go on counting).
    #[pyo3(signature = (take=false))]
    fn event_columns<'py>(&mut self, py: Python<'py>, take: bool) -> PyResult<Bound<'py, PyDict>> {
        let taken;
        let ev: &[Event] = if take {
            taken = self.inner.take_events();
            &taken
        } else {
            self.inner.events()
        };
        event_dict(py, ev, self.inner.dim())
    }
    /// Advances until the accumulated strain reaches `target`, releasing the GIL.
    fn run_to(&mut self, py: Python<'_>, target: f64) -> PyResult<()> {
        interruptible(py, &mut self.inner, |sim| sim.run_to(target))
    }
    /// Re-solves on the current network and empties the caches (see the core's docs).
    fn canonicalize(&mut self, py: Python<'_>) -> PyResult<()> {
        let inner = &mut self.inner;
        py.detach(|| inner.canonicalize()).map_err(|e| to_pyerr(py, e))
    }
    /// Sampling periods (every k-th collision, 0 = never) of the per-collision observables.
    #[pyo3(signature = (response_every, pre_state_every, fields_every))]
    fn set_observe(&mut self, py: Python<'_>, response_every: u64, pre_state_every: u64, fields_every: u64) -> PyResult<()> {
        self.inner.set_observe(Observe { response_every, pre_state_every, fields_every }).map_err(|e| to_pyerr(py, e))
    }
    /// Switches the contact law: "hard", or "soft" with its stiffness (see the core's
    /// `set_model`).
    #[pyo3(signature = (model, stiffness=None))]
    fn set_model(&mut self, py: Python<'_>, model: &str, stiffness: Option<f64>) -> PyResult<()> {
        let m = match (model, stiffness) {
            ("soft", None) => Err(AsmError::invalid("stiffness", "None", "a finite number > 0 with model=\"soft\"")),
            ("hard", Some(k)) => Err(AsmError::invalid("stiffness", k, "None with model=\"hard\"")),
            (name, k) => Model::from_name(name, k.unwrap_or(f64::NAN)),
        }
        .map_err(|e| to_pyerr(py, e))?;
        let inner = &mut self.inner;
        py.detach(|| inner.set_model(m)).map_err(|e| to_pyerr(py, e))
    }
    /// The contact law as (name, stiffness); the stiffness is None for "hard".
    fn model(&self) -> (&'static str, Option<f64>) {
        match self.inner.model() {
            Model::Hard => ("hard", None),
            Model::Soft { stiffness } => ("soft", Some(stiffness)),
        }
    }
    /// (largest, mean) overlap of the overlapping pairs of the neighbour list.
    fn overlaps(&self) -> (f64, f64) {
        self.inner.overlaps()
    }
    /// The hand-over to exact hard contacts: a projection onto touching and the exact LCP;
    /// the solves with the policy `solver` from then on.
    #[pyo3(signature = (solver = "pcg"))]
    fn to_exact(&mut self, py: Python<'_>, solver: &str) -> PyResult<()> {
        let policy = SolverPolicy::from_name(solver)
            .ok_or_else(|| to_pyerr(py, AsmError::invalid("solver", format!("{solver:?}"), SOLVERS)))?;
        let inner = &mut self.inner;
        py.detach(|| inner.to_exact(policy)).map_err(|e| to_pyerr(py, e))
    }
    fn observe(&self) -> (u64, u64, u64) {
        let o = self.inner.observe();
        (o.response_every, o.pre_state_every, o.fields_every)
    }
    #[getter]
    fn n_events(&self) -> u64 {
        self.inner.n_events()
    }
    #[getter]
    fn n_collisions(&self) -> u64 {
        self.inner.n_collisions()
    }
    fn rattlers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_vec(py, self.inner.rattlers())
    }
    /// The checkpoint state as a dict of arrays and numbers (exact float64 values).
    fn save<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let st = self.inner.save();
        let d = PyDict::new(py);
        d.set_item("dim", self.inner.dim())?;
        d.set_item("positions", PyArray1::from_vec(py, st.positions))?;
        d.set_item("radii", PyArray1::from_vec(py, st.radii))?;
        d.set_item("box_length", st.box_length)?;
        d.set_item("offset", st.offset)?;
        d.set_item("strain", st.strain)?;
        let (ens, target, rate) = match st.ensemble {
            Ensemble::Volume => ("volume", f64::NAN, f64::NAN),
            Ensemble::Pressure { target, max_compression_rate } => ("pressure", target, max_compression_rate),
        };
        d.set_item("ensemble", ens)?;
        d.set_item("target_pressure", target)?;
        d.set_item("max_compression_rate", rate)?;
        let a = st.accuracy;
        d.set_item(
            "accuracy",
            PyArray1::from_vec(py, vec![a.max_step, a.max_displacement, a.event_tol, a.force_tol, a.projection_tol, a.skin, a.solver_tol, a.trajectory_tol, a.step]),
        )?;
        d.set_item("solver", a.solver.name())?;
        d.set_item("integrator", a.integrator.name())?;
        d.set_item("model", st.model.name())?;
        d.set_item("stiffness", match st.model { Model::Soft { stiffness } => stiffness, Model::Hard => f64::NAN })?;
        let o = st.observe;
        d.set_item("observe", PyArray1::from_vec(py, vec![o.response_every, o.pre_state_every, o.fields_every]))?;
        d.set_item("net", PyArray1::from_vec(py, st.net.iter().flat_map(|&(i, k)| [i as i64, k as i64]).collect()))?;
        d.set_item("mask", PyArray1::from_vec(py, st.mask))?;
        d.set_item("forces", PyArray1::from_vec(py, st.forces))?;
        d.set_item("kappa", st.kappa)?;
        d.set_item("n_events", st.n_events)?;
        d.set_item("n_collisions", st.n_collisions)?;
        d.set_item("stats", stats_dict(py, st.stats)?)?;
        Ok(d)
    }
    /// A simulation rebuilt from `save()`'s dict.
    #[staticmethod]
    fn restore(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Self> {
        let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
            d.get_item(k)?.ok_or_else(|| to_pyerr(py, AsmError::invalid("checkpoint", format!("no {k:?}"), "a dict from save()")))
        };
        let vec_f = |k: &str| -> PyResult<Vec<f64>> { get(k)?.extract() };
        let dim: usize = get("dim")?.extract()?;
        let acc = vec_f("accuracy")?;
        let solver_name: String = get("solver")?.extract()?;
        let solver = SolverPolicy::from_name(&solver_name)
            .ok_or_else(|| to_pyerr(py, AsmError::invalid("solver", format!("{solver_name:?}"), SOLVERS)))?;
        let obs: Vec<u64> = get("observe")?.extract()?;
        let net: Vec<i64> = get("net")?.extract()?;
        let ens: String = get("ensemble")?.extract()?;
        let ensemble = match ens.as_str() {
            "volume" => Ensemble::Volume,
            _ => Ensemble::Pressure {
                target: get("target_pressure")?.extract()?,
                max_compression_rate: get("max_compression_rate")?.extract()?,
            },
        };
        // checkpoints written before trajectory_tol (step) existed hold 7 (8) knobs: the
        // default is taken, as for the integrator and the model
        if !(7..=9).contains(&acc.len()) || obs.len() != 3 || net.len() % 2 != 0 {
            return Err(to_pyerr(py, AsmError::invalid("checkpoint", "malformed accuracy/observe/net", "a dict from save()")));
        }
        let opt_str = |k: &str| -> PyResult<Option<String>> { d.get_item(k)?.map(|v| v.extract()).transpose() };
        let integrator = match opt_str("integrator")? {
            None => Integrator::Events,
            Some(name) => Integrator::from_name(&name).ok_or_else(|| to_pyerr(py, AsmError::invalid("integrator", format!("{name:?}"), Integrator::NAMES)))?,
        };
        let stiffness: f64 = d.get_item("stiffness")?.map(|v| v.extract()).transpose()?.unwrap_or(f64::NAN);
        let model = Model::from_name(&opt_str("model")?.unwrap_or_else(|| "hard".into()), stiffness).map_err(|e| to_pyerr(py, e))?;
        let sd: Bound<'_, PyDict> = get("stats")?.cast_into()?;
        let stat = |k: &str| -> PyResult<u64> { Ok(sd.get_item(k)?.map(|v| v.extract()).transpose()?.unwrap_or(0)) };
        let stats = Stats {
            collisions: stat("collisions")?,
            openings: stat("openings")?,
            steps: stat("steps")?,
            rejected_steps: stat("rejected_steps")?,
            lcp_iterations: stat("lcp_iterations")?,
            neighbour_rebuilds: stat("neighbour_rebuilds")?,
            symbolic: stat("symbolic_factorizations")?,
            numeric: stat("numeric_factorizations")?,
            solves: stat("solves")?,
            pcg_iterations: stat("pcg_iterations")?,
            prox_steps: stat("prox_steps")?,
            self_stress_pins: stat("self_stress_pins")?,
            responses: stat("responses")?,
            singular_responses: stat("singular_responses")?,
            pre_states: stat("pre_states")?,
            fields: stat("fields")?,
        };
        let st = SavedState {
            positions: vec_f("positions")?,
            radii: vec_f("radii")?,
            box_length: get("box_length")?.extract()?,
            offset: get("offset")?.extract()?,
            strain: get("strain")?.extract()?,
            ensemble,
            accuracy: Accuracy {
                max_step: acc[0],
                max_displacement: acc[1],
                event_tol: acc[2],
                force_tol: acc[3],
                projection_tol: acc[4],
                skin: acc[5],
                solver_tol: acc[6],
                trajectory_tol: acc.get(7).copied().unwrap_or(Accuracy::default().trajectory_tol),
                solver,
                integrator,
                step: acc.get(8).copied().unwrap_or(Accuracy::default().step),
            },
            model,
            observe: Observe { response_every: obs[0], pre_state_every: obs[1], fields_every: obs[2] },
            net: net.chunks_exact(2).map(|c| (c[0] as u32, c[1] as u32)).collect(),
            mask: get("mask")?.extract()?,
            forces: vec_f("forces")?,
            kappa: get("kappa")?.extract()?,
            n_events: get("n_events")?.extract()?,
            n_collisions: get("n_collisions")?.extract()?,
            stats,
        };
        let r: asm_core::Result<Box<dyn AnySim>> = match dim {
            2 => Simulation::<2>::restore(st).map(|s| Box::new(s) as Box<dyn AnySim>),
            3 => Simulation::<3>::restore(st).map(|s| Box::new(s) as Box<dyn AnySim>),
            d => Err(AsmError::invalid("dim", d, "2 or 3")),
        };
        Ok(PySimulation { inner: r.map_err(|e| to_pyerr(py, e))? })
    }
    /// Work counters as a dict.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_dict(py, self.inner.stats())
    }
    /// The floor of a collision's cost on the current contacts, timed here (seconds).
    fn floor<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let f = self.inner.floor();
        let d = PyDict::new(py);
        d.set_item("contacts", f.contacts)?;
        d.set_item("nnz_factor", f.nnz_factor)?;
        d.set_item("order_seconds", f.order_seconds)?;
        d.set_item("symbolic_seconds", f.symbolic_seconds)?;
        d.set_item("numeric_seconds", f.numeric_seconds)?;
        d.set_item("solve_pair_seconds", f.solve_pair_seconds)?;
        Ok(d)
    }
}

fn stats_dict<'py>(py: Python<'py>, s: Stats) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("collisions", s.collisions)?;
    d.set_item("openings", s.openings)?;
    d.set_item("steps", s.steps)?;
    d.set_item("rejected_steps", s.rejected_steps)?;
    d.set_item("lcp_iterations", s.lcp_iterations)?;
    d.set_item("neighbour_rebuilds", s.neighbour_rebuilds)?;
    d.set_item("symbolic_factorizations", s.symbolic)?;
    d.set_item("numeric_factorizations", s.numeric)?;
    d.set_item("solves", s.solves)?;
    d.set_item("pcg_iterations", s.pcg_iterations)?;
    d.set_item("prox_steps", s.prox_steps)?;
    d.set_item("self_stress_pins", s.self_stress_pins)?;
    d.set_item("responses", s.responses)?;
    d.set_item("singular_responses", s.singular_responses)?;
    d.set_item("pre_states", s.pre_states)?;
    d.set_item("fields", s.fields)?;
    Ok(d)
}

/// Columns of a list of events; pre-collision states as NaN-filled columns with `has_pre`,
/// response fields as a list with one dict (or None) per event.
fn event_dict<'py>(py: Python<'py>, ev: &[Event], dim: usize) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let col = |f: &dyn Fn(&Event) -> f64| PyArray1::from_vec(py, ev.iter().map(f).collect());
    let icol = |f: &dyn Fn(&Event) -> i64| PyArray1::from_vec(py, ev.iter().map(f).collect());
    d.set_item("id", icol(&|e| e.id as i64))?;
    d.set_item("is_collision", PyArray1::from_vec(py, ev.iter().map(|e| e.kind == EventKind::Collision).collect()))?;
    d.set_item("strain", col(&|e| e.strain))?;
    d.set_item("i", icol(&|e| e.i as i64))?;
    d.set_item("k", icol(&|e| e.k as i64))?;
    d.set_item("v_coll", col(&|e| e.v_coll))?;
    d.set_item("f_coll", col(&|e| e.f_coll))?;
    d.set_item("omega_v", col(&|e| e.omega_v))?;
    d.set_item("omega_c", col(&|e| e.omega_c))?;
    d.set_item("delta_sigma", col(&|e| e.delta_sigma))?;
    d.set_item("singular", PyArray1::from_vec(py, ev.iter().map(|e| e.singular).collect()))?;
    d.set_item("n_opened", icol(&|e| e.opened.len() as i64))?;
    let f_open: Vec<Vec<f64>> = ev.iter().map(|e| e.opened.iter().map(|o| o.2).collect()).collect();
    d.set_item("f_open", f_open)?;
    let open_i: Vec<Vec<i64>> = ev.iter().map(|e| e.opened.iter().map(|o| o.0 as i64).collect()).collect();
    let open_k: Vec<Vec<i64>> = ev.iter().map(|e| e.opened.iter().map(|o| o.1 as i64).collect()).collect();
    d.set_item("open_i", open_i)?;
    d.set_item("open_k", open_k)?;
    d.set_item("has_pre", PyArray1::from_vec(py, ev.iter().map(|e| e.pre.is_some()).collect()))?;
    let pre = |f: &dyn Fn(&asm_core::PreState) -> f64| col(&|e| e.pre.as_ref().map_or(f64::NAN, f));
    d.set_item("pressure", pre(&|p| p.pressure))?;
    d.set_item("shear_stress", pre(&|p| p.shear_stress))?;
    d.set_item("n_contacts", pre(&|p| p.n_contacts as f64))?;
    d.set_item("z", pre(&|p| p.z))?;
    d.set_item("z_rattler_free", pre(&|p| p.z_rattler_free))?;
    d.set_item("n_rattlers", pre(&|p| p.n_rattlers as f64))?;
    d.set_item("f_min", pre(&|p| p.f_min))?;
    d.set_item("rms_vna", pre(&|p| p.rms_vna))?;
    let fields = pyo3::types::PyList::empty(py);
    for e in ev {
        match &e.fields {
            None => fields.append(py.None())?,
            Some(f) => {
                let fd = PyDict::new(py);
                let m = f.contacts.len();
                let pairs: Vec<i64> = f.contacts.iter().flat_map(|&(i, k)| [i as i64, k as i64]).collect();
                fd.set_item("contacts", PyArray1::from_vec(py, pairs).reshape([m, 2])?)?;
                fd.set_item("forces", PyArray1::from_vec(py, f.forces.clone()))?;
                fd.set_item("delta_f", PyArray1::from_vec(py, f.delta_f.clone()))?;
                fd.set_item("delta_v", flat2(py, f.delta_v.clone(), dim)?)?;
                fd.set_item("positions", flat2(py, f.positions.clone(), dim)?)?;
                fd.set_item("box_length", f.box_length)?;
                fd.set_item("offset", f.offset)?;
                fields.append(fd)?;
            }
        }
    }
    d.set_item("fields", fields)?;
    Ok(d)
}

fn flat2<'py>(py: Python<'py>, v: Vec<f64>, d: usize) -> PyResult<Bound<'py, PyAny>> {
    let n = v.len() / d;
    Ok(PyArray1::from_vec(py, v).reshape([n, d])?.into_any())
}

/// The compiled module `asm_rs._asm_rs`.
#[pymodule]
fn _asm_rs(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySimulation>()?;
    m.add_class::<PyPreparation>()?;
    m.add_function(wrap_pyfunction!(accuracy_preset, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
