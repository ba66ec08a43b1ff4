"""The project's user-facing error types.

Every problem caused by the user's input (a malformed file, a missing path, a size that does not match
the camera) raises a subclass of :class:`MochaError`. The CLI prints its one-line message and exits
with status 2; programming errors keep their traceback.
"""

from __future__ import annotations

import os

__all__ = ["MochaError", "MochaFormatError", "MochaInputError", "MochaTrainingError"]


class MochaError(Exception):
    """Base class of all errors caused by bad user input (a file, a setting, a training recipe)."""


class MochaFormatError(MochaError):
    """A file that exists but does not hold what its format requires.

    The message always names the file, the line (when the format is line-based) and what was
    expected, e.g. ``cams/00000003_cam.txt, line 8: expected 3 numbers for a row of K, got 'a b c'``.
    """

    def __init__(self, path: str | os.PathLike, reason: str, line: int | None = None):
        self.path = os.fspath(path)
        self.reason = reason
        self.line = line
        where = self.path if line is None else f"{self.path}, line {line}"
        super().__init__(f"{where}: {reason}")


class MochaInputError(MochaError):
    """A missing file or folder, or inputs that are inconsistent with each other."""


class MochaTrainingError(MochaError):
    """A training run that cannot go on, e.g. ``max_consecutive_skips`` steps in a row with non-finite
    gradients: a recipe (learning rate, precision, data) that diverges, reported in one line that names
    the step and the first parameter at fault."""
