"""Errors that name what is wrong; the CLI prints them as one line and exits non-zero."""

from __future__ import annotations

from pathlib import Path

# Exit codes of every `hett-uav` command (docs/onboard.md lists them for `fly` and `mission`).
EXIT_OK = 0  # done: a flight ended by the policy's stop (or the command did what it was asked)
EXIT_INTERNAL = 1  # an internal error: a bug, reported with where its log is
EXIT_REFUSED = 2  # bad input or a refused request, before anything was armed or written
EXIT_INCOMPLETE = 3  # a flight that ended without the policy's stop: step limit, left the map
EXIT_OPERATOR = 4  # an operator took over (mode change from a ground station)
EXIT_FLIGHT_FAILED = 5  # a flight that failed: failsafe, link, telemetry or camera lost, a dead thread
EXIT_INTERRUPTED = 130  # SIGINT / SIGTERM (after the vehicle was told to hold)
EXIT_BROKEN_PIPE = 141  # the reader of stdout went away (`| head`): 128 + SIGPIPE, as a shell tool's


class HettError(Exception):
    """Base class for every error caused by bad input or a refused request."""

    exit_code = EXIT_REFUSED


class FormatError(HettError):
    """A data file that does not follow the CityNav format: names the file, record and field."""

    def __init__(self, path: str | Path, index: object = None, field: str | None = None, problem: str = ""):
        self.path = str(path)
        self.index = index
        self.field = field
        self.problem = problem
        where = self.path
        if index is not None:
            where += f": record {index}"
        if field is not None:
            where += f": field '{field}'"
        super().__init__(f"{where}: {problem}" if problem else where)


class UnknownMapError(HettError):
    """A map name that the data root does not contain."""


class DataRootError(HettError):
    """A data root that is missing or lacks the files a command needs."""
