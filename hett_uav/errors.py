"""Errors that name what is wrong; the CLI prints them as one line and exits non-zero."""

from __future__ import annotations

from pathlib import Path


class HettError(Exception):
    """Base class for every error caused by bad input or a refused request."""

    exit_code = 2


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
