"""The built-in synthetic city: where it lives, and generating it on first use."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from hett_uav.citynav.layout import DataRoot
from hett_uav.errors import DataRootError

DEFAULT_SEED = 0
_COMPLETE = ".complete"


def cache_dir() -> Path:
    """`$HETT_UAV_CACHE`, else `$XDG_CACHE_HOME/hett-uav`, else `~/.cache/hett-uav`."""
    env = os.environ.get("HETT_UAV_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return Path(xdg) / "hett-uav" if xdg else Path.home() / ".cache" / "hett-uav"


def generator_fingerprint() -> str:
    """A digest of the generator's source: a changed generator never reuses a city cached by an older one."""
    import hashlib
    from importlib import resources

    digest = hashlib.sha256()
    pkg = resources.files("hett_uav.citynav.synth")
    for name in sorted(p.name for p in pkg.iterdir() if p.name.endswith(".py")):
        digest.update(name.encode())
        digest.update(pkg.joinpath(name).read_bytes().replace(b"\r\n", b"\n"))
    return digest.hexdigest()[:12]


def default_data_root() -> Path:
    """Where the built-in city of this generator (version, seed, source digest) is cached."""
    from hett_uav.citynav.synth.build import SYNTH_VERSION

    return cache_dir() / f"synth-{SYNTH_VERSION}-seed{DEFAULT_SEED}-{generator_fingerprint()}"


def is_complete(path: Path) -> bool:
    return (Path(path) / _COMPLETE).exists()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Remove `.NAME.PID.*` siblings of `out` left by a generator that was killed (its PID no longer runs);
    returns what was removed. A killed process cannot clean up after itself; the next run does."""
    out = Path(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.glob(f".{out.name}.*"):
        pid_text = p.name[len(out.name) + 2:].split(".", 1)[0]
        if not p.is_dir() or not pid_text.isdigit() or int(pid_text) == os.getpid() or _pid_alive(int(pid_text)):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def generate_into(out: Path, progress: bool = True, **synth_kwargs) -> Path:
    """Generate a synthetic city into `out` via a temporary sibling folder renamed at the end.

    `out` is replaced only once the new city is complete: a run killed midway leaves the old one intact
    (and its `.NAME.PID.*` temporary folder, which the next run removes)."""
    from hett_uav.citynav.synth import generate

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", dir=out.parent))
    try:
        generate(tmp, progress=progress, **synth_kwargs)
        (tmp / _COMPLETE).write_text("ok\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def ensure_data(path: str | Path | None = None, progress: bool = True) -> Path:
    """The data root a command should use: `path` if given (it must exist), else the built-in city."""
    if path is not None:
        root = DataRoot(path)
        root.check()
        return root.path
    root = default_data_root()
    if not is_complete(root):
        print(f"hett-uav: generating the built-in synthetic city into {root} (first use only)", flush=True)
        generate_into(root, progress=progress, seed=DEFAULT_SEED)
    return root


def default_map_name(root: str | Path) -> str:
    """The map commands use when none is named: the manifest's choice, else the first map of the root."""
    root = Path(root)
    manifest = DataRoot(root).manifest_path
    if manifest.exists():
        name = json.loads(manifest.read_text(encoding="utf-8")).get("default_map")
        if name:
            return name
    names = DataRoot(root).map_names()
    if not names:
        raise DataRootError(f"data root {root} has no maps under rgbd/")
    return names[0]
