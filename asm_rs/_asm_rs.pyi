"""Type stub of the compiled module (private: use asm_rs.Simulation)."""

from typing import Any, Literal

import numpy as np
import numpy.typing as npt

__version__: str

class _Preparation:
    stage: Literal["compression", "equilibration", "done"]
    target: tuple[str, float]
    equilibration_strain: float
    compressed_at: float | None
    def to_dict(self) -> dict[str, object]: ...
    @staticmethod
    def from_dict(d: dict[str, object]) -> _Preparation: ...

class _Simulation:
    @staticmethod
    def from_state(
        positions: npt.NDArray[np.float64],
        radii: npt.NDArray[np.float64],
        box_length: float,
        lees_edwards_offset: float,
        ensemble: str,
        pressure: float | None,
        max_compression_rate: float,
        accuracy: dict[str, object] | None = None,
    ) -> _Simulation: ...
    @staticmethod
    def start(
        dim: int,
        n: int,
        pressure: float | None,
        phi: float | None,
        sizes: str,
        size_ratio: float,
        seed: int,
        max_compression_rate: float,
        equilibration_strain: float,
        start: str,
        accuracy: dict[str, object] | None = None,
    ) -> tuple[_Simulation, _Preparation]: ...
    def run(self, strain: float) -> None: ...
    def start_from(self, pressure: float, max_compression_rate: float, equilibration_strain: float) -> _Preparation: ...
    def advance(self, prep: _Preparation) -> Literal["compression", "equilibration", "done"]: ...
    def reset_log(self) -> None: ...
    dim: int
    n: int
    strain: float
    positions: npt.NDArray[np.float64]
    velocities: npt.NDArray[np.float64]
    nonaffine_velocities: npt.NDArray[np.float64]
    radii: npt.NDArray[np.float64]
    box_length: float
    lees_edwards_offset: float
    contacts: npt.NDArray[np.int64]
    forces: npt.NDArray[np.float64]
    contact_gaps: npt.NDArray[np.float64]
    pressure: float
    shear_stress: float
    packing_fraction: float
    dilation_rate: float
    ensemble: str
    target_pressure: float | None
    max_compression_rate: float | None
    def accuracy(self) -> dict[str, object]: ...
    def constraint_triplets(
        self,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]: ...
    def event_columns(self, take: bool = False) -> dict[str, Any]: ...
    def stats(self) -> dict[str, int]: ...
    def floor(self) -> dict[str, float]: ...
    def run_to(self, target: float) -> None: ...
    def canonicalize(self) -> None: ...
    def set_observe(self, response_every: int, pre_state_every: int, fields_every: int) -> None: ...
    def observe(self) -> tuple[int, int, int]: ...
    def set_model(self, model: str, stiffness: float | None = None) -> None: ...
    def model(self) -> tuple[str, float | None]: ...
    def to_exact(self, solver: str = "pcg") -> None: ...
    def overlaps(self) -> tuple[float, float]: ...
    n_events: int
    n_collisions: int
    def rattlers(self) -> npt.NDArray[np.bool_]: ...
    def save(self) -> dict[str, Any]: ...
    @staticmethod
    def restore(d: dict[str, Any]) -> _Simulation: ...

def accuracy_preset(name: str) -> dict[str, object]: ...
