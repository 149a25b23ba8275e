"""The one error type that the command line turns into exit code 1 with a one-line message."""

from __future__ import annotations

from pathlib import Path


class DawnDataError(Exception):
    """Bad input: names the offending file and says what is wrong with it."""

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)

    def __reduce__(self):  # raised in a worker process, it reaches the converting one whole
        return type(self), (self.path, self.problem)


class SkipLog(Exception):
    """A log that cannot be used (e.g. empty) while the rest of the corpus can: skipped and reported."""

    def __init__(self, log: str, reason: str) -> None:
        self.log = log
        self.reason = reason
        super().__init__(f"{log}: {reason}")

    def __reduce__(self):
        return type(self), (self.log, self.reason)
