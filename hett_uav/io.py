"""Atomic file writes (a reader never sees a half-written file, a crash never destroys the old one), and
configs read back from their JSON form."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[Any]:
    """Open a temporary file beside `path`; on success fsync and rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    binary = "b" in mode
    try:
        os.chmod(tmp, 0o644)
        with os.fdopen(fd, mode, encoding=None if binary else encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj: Any, indent: int | None = None) -> None:
    """Write JSON atomically."""
    with atomic_write(path) as f:
        json.dump(obj, f, indent=indent)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write bytes atomically."""
    with atomic_write(path, "wb") as f:
        f.write(data)


def config_from_dict(cls: type[T], d: Any, error: type[Exception], what: str) -> T:
    """Build the dataclass `cls` from a JSON object, refusing a non-object or an unknown field with
    `error` ("unknown {what} fields [...]"), so a config written by a newer or mistyped file never loads
    silently with defaults."""
    if not isinstance(d, dict):
        raise error(f"{what} must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - {f.name for f in fields(cls)})
    if unknown:
        raise error(f"unknown {what} fields {unknown}")
    return cls(**d)


def check_writable(path: str | Path, error: type[Exception]) -> Path:
    """`path` as a Path, or `error` when the file could not be written there: the path is a folder, or its
    nearest existing ancestor is not a writable folder. Creates nothing (the folders are made when the file
    is written), so a command can refuse a bad output path before its work."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path} is a folder, not a file to write")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise error(f"cannot write {path}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise error(f"cannot write {path}: {folder} is not writable")
    return path
