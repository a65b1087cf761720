"""The one error type for user mistakes: the CLI prints it as one line, no traceback."""

from __future__ import annotations

from pathlib import Path


class AnnotatorError(Exception):
    """A problem with the user's input (a file, a flag, a model), worded for the user.

    The CLI prints ``annotator: error: <message>`` and exits with code 2.
    """


def file_error(path: str | Path, problem: str) -> AnnotatorError:
    """An error that names the file first: ``<path>: <problem>``."""
    return AnnotatorError(f"{path}: {problem}")


class SaveError(AnnotatorError):
    """Labels could not be written (disk full, read-only folder, ...); the edit is kept in memory."""
