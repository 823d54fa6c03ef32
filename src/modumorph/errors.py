"""User-facing errors.

Every problem a user can cause (a bad file, an unknown name, a robot too large for the model)
is raised as a :class:`ModumorphError` whose message is one line naming the file or field and
what was expected. The CLI prints that line and exits non-zero, never a traceback.
"""

from __future__ import annotations

from pathlib import Path


class ModumorphError(Exception):
    """An error caused by input; its message is a complete one-line explanation."""


class RobotFileError(ModumorphError):
    """A robot file (MJCF or metadata) is missing, malformed or not a UNIMAL robot."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class ConfigError(ModumorphError):
    """A configuration value or name is invalid."""
