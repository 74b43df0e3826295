"""What several bench scripts share: CPU hogs beside a run, repeated runs on fresh reliability rigs, and
HETT checkpoints named by path or git revision with what their view encoder costs.

A bench script imports it as `import _common` (Python puts the script's folder, bench/, on sys.path).
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHIPPED = "hett_uav/assets/hett_default.safetensors"  # the shipped checkpoint, relative to the repository


@contextlib.contextmanager
def cpu_hogs(on: bool) -> Iterator[list[subprocess.Popen]]:
    """With `on`, one busy-looping process per CPU (a loaded CI runner) for the length of the block."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)] \
        if on else []
    try:
        yield hogs
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def reliability_modules() -> None:
    """Put tests/reliability on sys.path: its harness (`Rig`) and scenarios are what these benches run."""
    path = str(REPO / "tests" / "reliability")
    if path not in sys.path:
        sys.path.insert(0, path)


def repeat_on_rigs(tmp: Path, name: str, repeat: int, start_rig: Callable[[Path], object | None],
                   run: Callable[[object | None, Path], tuple]) -> list[tuple | str]:
    """`run(rig, work)` `repeat` times, each in a fresh folder TMP/NAME-I on a fresh rig (`start_rig(work)`;
    None: the run starts what it needs), the rig closed after each run. Each result is `run`'s tuple (its
    figure first), or for a run whose check failed (AssertionError) the first line of the message."""
    results: list[tuple | str] = []
    for i in range(repeat):
        work = Path(tmp) / f"{name}-{i}"
        work.mkdir()
        rig = None
        try:
            rig = start_rig(work)
            results.append(run(rig, work))
        except AssertionError as exc:
            results.append((str(exc).splitlines() or [type(exc).__name__])[0][:80])
        finally:
            if rig is not None:
                rig.close()
    return results


def median_min_max(values: list[float]) -> str:
    """The median, min and max of the finite values, 7 columns each ("-" each when there are none)."""
    ok = [v for v in values if math.isfinite(v)]
    if not ok:
        return " ".join(["      -"] * 3)
    return " ".join(f"{v:7.2f}" for v in (statistics.median(ok), min(ok), max(ok)))


def checkpoint_at(rev_or_path: str, tmp: Path) -> Path:
    """A HETT checkpoint for REV_OR_PATH: an existing file as it is, otherwise the shipped checkpoint pair
    (SHIPPED and its .json sidecar) of the git revision REV, extracted with `git show REV:PATH` into `tmp`.
    Raises HettError when it is neither a file nor a revision that holds the pair."""
    from hett_uav.errors import HettError

    path = Path(rev_or_path)
    if path.is_file():
        return path
    if rev_or_path.startswith("-"):
        raise HettError(f"{rev_or_path!r} is neither an existing checkpoint file nor a git revision")
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet", f"{rev_or_path}^{{commit}}"],
                         capture_output=True, text=True)
    if rev.returncode != 0:
        raise HettError(f"{rev_or_path!r} is neither an existing checkpoint file nor a git revision "
                        f"of {REPO}")
    commit = rev.stdout.strip()
    out = Path(tmp) / commit[:12]
    out.mkdir(parents=True, exist_ok=True)
    for rel in (SHIPPED, str(Path(SHIPPED).with_suffix(".json"))):
        dst = out / Path(rel).name
        with open(dst, "wb") as f:
            got = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:{rel}"], stdout=f,
                                 stderr=subprocess.PIPE, text=False)
        if got.returncode != 0:
            raise HettError(f"revision {rev_or_path} ({commit[:12]}) has no {rel}: "
                            f"{got.stderr.decode(errors='replace').strip()}")
    return out / Path(SHIPPED).name


def view_encoder_flops(model) -> dict[str, int]:
    """FLOPs (2 x multiply-adds) a decision of what HETT's `encode_visual` runs: "darknet" the Darknet's
    (`estimate_flops`; 0 when the model has none) and "view path" the view path's (2 x `view_macs`; 0
    when it has none)."""
    from hett_uav.policy.viewpath import view_macs

    darknet = model.estimate_flops()["darknet"] if model.darknet is not None else 0
    vp = 2 * view_macs(model.viewpath) if model.viewpath is not None else 0
    return {"darknet": darknet, "view path": vp}


def describe_view_encoder(model) -> str:
    """One line: which view encoder(s) a HETT model runs and their GFLOP a view."""
    f = view_encoder_flops(model)
    parts = [f"{name} {f[name] / 1e9:.3f}" for name in ("darknet", "view path") if f[name]]
    return (f"view_encoder {model.config.view_encoder!r}: " + " + ".join(parts)
            + f" = {sum(f.values()) / 1e9:.3f} GFLOP a view" + ("" if model.darknet is not None
                                                                 else " (no Darknet in this model)"))
