"""The exceptions of the vision core.

    AtdnError
    ├── DataFormatError     a file on disk is missing or malformed (names the file and line)
    ├── ShapeError          an array or tensor has the wrong shape (says what it got)
    ├── ConfigError         an option or a combination of options is invalid
    ├── WeightsError        a checkpoint is missing, unreadable or of the wrong kind
    └── StoppedError        a long computation was asked to stop before it finished

The CLI turns any of these into one line on stderr and exit code 1.
"""

from __future__ import annotations

from pathlib import Path


class AtdnError(Exception):
    """Root of every error the vision core raises on purpose."""


class DataFormatError(AtdnError):
    """A data file or folder is missing or malformed."""

    def __init__(self, path: str | Path, problem: str, *, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}:{line}" if line is not None else str(self.path)
        super().__init__(f"{where}: {problem}")


class ShapeError(AtdnError, ValueError):
    """An input does not have the shape the function documents."""


class ConfigError(AtdnError, ValueError):
    """An option is out of range or conflicts with another."""


class WeightsError(AtdnError):
    """A checkpoint is missing, unreadable, or not the kind of model asked for."""


class StoppedError(AtdnError):
    """A long computation (a training run) stopped early because its caller asked it to."""
