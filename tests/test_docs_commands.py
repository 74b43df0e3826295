"""Every shell block of README.md and docs/*.md works as written.

A fenced block tagged `bash`, `sh` or `shell` is a list of commands (one per line, `\\` continues a
line, `#` starts a comment). By default each command runs, as written, with bash in a scratch folder
that links every top-level entry of the repository (so `missions/` resolves and outputs land in the
scratch folder), and must exit 0.

A block may be marked, on the line just before its fence, with one of

    <!-- docs-test: check-only: WHY -->
    <!-- docs-test: exit 0,3: WHY -->

`exit CODES` runs the block and accepts those exit codes (a HETT flight that ends by its decision limit
exits 3, and its summary says so); WHY says when each happens.

Its commands are then checked, not run: each `hett-uav ...` command (also `python -m hett_uav.cli`,
`torchrun ... -m hett_uav.cli`) is parsed by the real parser, so an unknown flag or a bad value fails;
`fly` is also planned (data root, map, start pose, episode, instruction grounded on the landmarks)
without starting a vehicle; any command with `--map` has the map checked against the data root. Lines
that are not `hett-uav` commands (pip, bash scripts) are not checked in such a block: WHY must say why
the block cannot run here (a training run of an hour, fixed ports a test must not bind, an install).
Blocks that are output or diagrams are untagged or tagged `text`, and are not read.

Identical commands run once. The whole run is marked slow (it flies the documented flights).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SHELL_TAGS = {"bash", "sh", "shell"}
MARKER = re.compile(r"<!--\s*docs-test:\s*(?:(?P<check>check-only)|exit\s+(?P<codes>[\d,\s]+)):\s*"
                    r"(?P<why>[^>]*?)\s*-->")
FENCE = re.compile(r"^```(?P<tag>[\w-]*)\s*$")
RUN_TIMEOUT_S = 300


@dataclass
class Command:
    doc: str
    line: int
    text: str
    check_only: str | None  # the reason, for a check-only block
    exit_codes: tuple[int, ...] = (0,)

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"


def _logical_lines(body: list[str], first_line: int) -> list[tuple[int, str]]:
    out, buf, start = [], "", first_line
    for i, raw in enumerate(body):
        if not buf:
            start = first_line + i
        if raw.rstrip().endswith("\\"):
            buf += raw.rstrip()[:-1] + " "
            continue
        buf += raw
        text = buf.strip()
        buf = ""
        if text and not text.startswith("#"):
            out.append((start, text))
    return out


def collect_commands(paths: list[Path] = DOCS) -> list[Command]:
    """The commands of every shell block of `paths`, with their block's check-only reason."""
    commands = []
    for path in paths:
        lines = path.read_text(encoding="utf-8").splitlines()
        i = 0
        while i < len(lines):
            m = FENCE.match(lines[i])
            if not m:
                i += 1
                continue
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            if m.group("tag") in SHELL_TAGS:
                prev = next((lines[k] for k in range(i - 1, -1, -1) if lines[k].strip()), "")
                marker = MARKER.search(prev)
                why = marker.group("why") if marker and marker.group("check") else None
                codes = (tuple(int(c) for c in re.split(r"[,\s]+", marker.group("codes").strip()))
                         if marker and marker.group("codes") else (0,))
                for n, text in _logical_lines(lines[i + 1:j], i + 2):
                    commands.append(Command(path.relative_to(REPO).as_posix(), n, text, why, codes))
            i = j + 1
    return commands


def hett_argv(text: str) -> list[str] | None:
    """The `hett-uav` arguments of a command line (after the program name), or None if it is not one."""
    try:
        words = shlex.split(text, comments=True)
    except ValueError:
        return None
    for k, w in enumerate(words):
        if Path(w).name == "hett-uav":
            return _until_shell_operator(words[k + 1:])
        if w == "-m" and k + 1 < len(words) and words[k + 1] == "hett_uav.cli":
            return _until_shell_operator(words[k + 2:])
    return None


def _until_shell_operator(words: list[str]) -> list[str]:
    """The words of one command: up to a pipe, a list operator or a redirection."""
    for k, w in enumerate(words):
        if w in ("|", "||", "&&", ";", "&") or re.fullmatch(r"\d?>>?.*", w):
            return words[:k]
    return words


def check_command(argv: list[str]) -> None:
    """Parse `argv` with the real parser; plan a `fly`; check a `--map` against its data root."""
    from hett_uav.cli import build_parser

    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        args = build_parser(command).parse_args(argv)
    except SystemExit as exc:
        raise AssertionError(f"does not parse (exit {exc.code}); see the error above") from None
    if command == "fly":
        from hett_uav.onboard.cli_fly import check_request, plan_flight

        check_request(args)
        plan_flight(args)
        return
    map_name = getattr(args, "map", None) or getattr(args, "map_name", None)
    if map_name:
        from hett_uav.citynav import cache
        from hett_uav.citynav.layout import DataRoot

        DataRoot(cache.ensure_data(getattr(args, "data", None))).require_map(map_name)


COMMANDS = collect_commands()


def test_the_docs_have_commands():
    assert len(COMMANDS) >= 10 and any(c.check_only is None for c in COMMANDS)


def test_a_check_only_block_says_why():
    assert all(c.check_only for c in COMMANDS if c.check_only is not None)


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.check_only is not None],
                         ids=lambda c: c.id)
def test_checked_command(cmd):
    argv = hett_argv(cmd.text)
    if argv is None:
        pytest.skip(f"not a hett-uav command, in a check-only block ({cmd.check_only})")
    check_command(argv)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A folder that links the repository's top-level entries: relative paths of the docs resolve,
    whatever a command writes stays here."""
    d = tmp_path_factory.mktemp("docs-run")
    for entry in REPO.iterdir():
        if entry.name not in (".git", ".venv", "runs"):
            (d / entry.name).symlink_to(entry)
    return d


_RAN: dict[str, subprocess.CompletedProcess] = {}


def _run(cmd: Command, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    """Run one documented command in its own process group; past the time limit the whole group is
    killed (a documented command may start children) and the test fails naming the rule."""
    import signal

    proc = subprocess.Popen(["bash", "-c", cmd.text], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"{cmd.id}: `{cmd.text}` ran past {RUN_TIMEOUT_S} s; a command that does not end by "
                    f"itself (a vehicle, a ground station) belongs in a check-only block")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever it left running in the background
        except ProcessLookupError:
            pass
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.slow
@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.check_only is None], ids=lambda c: c.id)
def test_documented_command_runs_as_written(cmd, scratch):
    if cmd.text not in _RAN:
        env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        _RAN[cmd.text] = _run(cmd, scratch, env)
    out = _RAN[cmd.text]
    assert out.returncode in cmd.exit_codes, (f"{cmd.id}: `{cmd.text}` exited {out.returncode}\n"
                                 f"stdout: {out.stdout[-1500:]}\nstderr: {out.stderr[-1500:]}")
