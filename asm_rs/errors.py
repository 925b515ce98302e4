"""Exceptions raised by asm_rs. Every one derives from :class:`AsmError`."""

from __future__ import annotations

__all__ = ["AsmError", "InputError", "MissingDependencyError", "OverlapError", "UnreachableError", "NumericalError"]


class AsmError(Exception):
    """Base class of every asm_rs error."""


class InputError(AsmError, ValueError):
    """Bad input: the message names the field, the value given and what is allowed."""


class OverlapError(InputError):
    """Two particles of an initial configuration overlap."""


class UnreachableError(InputError):
    """A requested target cannot be reached: a packing fraction beyond jamming, or a pressure
    that a system this small cannot carry (its box would shrink below the smallest side the
    neighbour search allows)."""


class NumericalError(AsmError, RuntimeError):
    """A step could not be completed to the requested accuracy (the state is left as it was
    at the last resolved event)."""


class MissingDependencyError(AsmError, ModuleNotFoundError):
    """An optional package that a feature needs is not installed; the message names it and
    the command that installs it."""

    def __init__(self, package: str, feature: str, extra: str) -> None:
        super().__init__(
            f"{feature} need {package}, which is not installed: in a clone run "
            f"`.venv/bin/pip install -e .[{extra}]`, elsewhere `pip install asm-rs[{extra}]`"
        )
        self.name = package
