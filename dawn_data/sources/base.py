"""The one small interface every corpus implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

from dawn_data.errors import DawnDataError
from dawn_data.records import LogRecord


class Source(ABC):
    """A corpus reader: list its logs, then read one log at a time.

    `list_logs` must be deterministic (sorted) so that sharding and resume are reproducible.
    `read_log` may be called in a worker process: it opens whatever it needs itself.
    Errors in the input raise `DawnDataError(path, problem)`.

    Options. A source names the keyword options it accepts in `OPTIONS` (values may arrive as
    strings, from `dawn-data convert -O KEY=VALUE`); a subclass consumes its own as keyword
    parameters and passes the rest on, and any key left that `OPTIONS` does not name is refused
    here, with the accepted list, so that a misspelt option never goes unnoticed.
    """

    name: str = ""
    OPTIONS: tuple[str, ...] = ()
    # True for a source whose index is costly to load and whose `read_log` is cheap metadata work:
    # the converter then reads every log in its own process, from the one loaded index, and hands
    # the records to its workers, whose frames' image loaders must therefore pickle.
    read_in_parent: bool = False

    def __init__(self, root: Path, **options: object) -> None:
        self.root = Path(root)
        unknown = sorted(set(options) - set(self.OPTIONS))
        if unknown:
            accepted = ", ".join(self.OPTIONS) or "none"
            raise DawnDataError(
                self.root, f"unknown {self.name} option(s) {', '.join(unknown)}; accepted: {accepted}"
            )
        self.options = options

    @abstractmethod
    def list_logs(self) -> list[str]:
        """Names of the logs under `root`, sorted."""

    @abstractmethod
    def read_log(self, log: str) -> LogRecord:
        """Read one log; frames may be an iterator that loads pixels lazily."""
