"""asm_rs: the affine solvent model of dense suspension flow near jamming.

N frictionless hard disks or spheres in a viscous solvent under simple shear, overdamped,
with exact hard contacts; every collision is an event with its linear-response observables.
"""

from . import errors
from ._asm_rs import __version__
from ._progress import PrepareProgress
from ._simulation import Accuracy, Simulation, accuracy_preset
from .runner import info, read_table, run_scene
from .scene import Scene
from .sweeps import Sweep, scan, sweep, sweep_info, thin
from .errors import AsmError, InputError, MissingDependencyError, NumericalError, OverlapError, UnreachableError

__all__ = [
    "__version__",
    "Accuracy",
    "accuracy_preset",
    "AsmError",
    "InputError",
    "MissingDependencyError",
    "NumericalError",
    "OverlapError",
    "PrepareProgress",
    "Scene",
    "Simulation",
    "Sweep",
    "UnreachableError",
    "errors",
    "info",
    "read_table",
    "run_scene",
    "scan",
    "sweep",
    "sweep_info",
    "thin",
]
