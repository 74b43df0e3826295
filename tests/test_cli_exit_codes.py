"""`hett-uav` exit codes: a bug gives one line naming it and where its traceback went, exit 1."""

from __future__ import annotations

import importlib.machinery
import sys
import tempfile
import types

from hett_uav import cli
from hett_uav.errors import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_REFUSED, HettError


def _fake_command(monkeypatch, exc: BaseException) -> None:
    mod = types.ModuleType("hett_uav_fake_cmd")
    mod.__spec__ = importlib.machinery.ModuleSpec("hett_uav_fake_cmd", None)

    def run(args):
        raise exc

    mod.add_arguments = lambda parser: None
    mod.run = run
    monkeypatch.setitem(sys.modules, "hett_uav_fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "boom", ("hett_uav_fake_cmd", "a command with a bug"))


def test_unexpected_exception_is_one_line_and_a_traceback_file(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    _fake_command(monkeypatch, ZeroDivisionError("division by zero in the planner"))
    assert cli.main(["boom"]) == EXIT_INTERNAL
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("hett-uav boom: internal error: ZeroDivisionError: division by zero in the planner")
    files = list(tmp_path.glob("hett-uav-boom-*.traceback.txt"))
    assert len(files) == 1 and str(files[0]) in err
    text = files[0].read_text()
    assert text.startswith("hett-uav boom\n") and "Traceback" in text and "in run" in text


def test_refusal_and_interrupt_keep_their_codes(monkeypatch, capsys):
    _fake_command(monkeypatch, HettError("no such landmark"))
    assert cli.main(["boom"]) == EXIT_REFUSED
    assert capsys.readouterr().err.strip() == "hett-uav boom: error: no such landmark"
    _fake_command(monkeypatch, KeyboardInterrupt())
    assert cli.main(["boom"]) == EXIT_INTERRUPTED


def test_a_reader_that_goes_away_keeps_the_report(tmp_path):
    """`hett-uav eval ... --json R | head`: the table cannot reach stdout; the report is written all the
    same, and the exit is 141 (128 + SIGPIPE) without an 'internal error'."""
    import json
    import subprocess

    from hett_uav.errors import EXIT_BROKEN_PIPE

    report = tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "hett_uav.cli", "eval", "--split", "val_unseen", "--agent",
                             "random", "--episodes", "3", "--no-progress", "--json", str(report)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the command prints anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == EXIT_BROKEN_PIPE, err
    assert "internal error" not in err
    assert len(json.loads(report.read_text())["episodes"]) == 3


def test_docs_list_every_exit_code():
    """docs/onboard.md's table has one row per constant of hett_uav/errors.py, with its number."""
    from pathlib import Path

    from hett_uav import errors

    doc = (Path(__file__).resolve().parent.parent / "docs" / "onboard.md").read_text(encoding="utf-8")
    table = doc.split("## Exit codes", 1)[1]
    codes = {name: value for name, value in vars(errors).items() if name.startswith("EXIT_")}
    assert len(codes) == 8
    for name, value in codes.items():
        assert f"| {value} | `{name}` |" in table, name


_QUICK_EXIT = """
import atexit, sys, threading, time
import torch
from hett_uav.cli import exit_without_teardown
atexit.register(lambda: print("exit handler ran", flush=True))
print("buffered line", end="")  # not flushed yet: the exit must flush it
sys.stderr.write("an error line")
if sys.argv[1] == "thread":
    threading.Thread(target=time.sleep, args=(0.3,)).start()  # non-daemon: the normal exit joins it
exit_without_teardown(int(sys.argv[2]))
print(" returned", end="")
sys.exit(int(sys.argv[2]) + 1)
"""


def test_a_finished_torch_process_exits_with_its_code_its_output_and_its_exit_handlers():
    """The program's quick exit (no interpreter teardown once torch is loaded) keeps what a normal exit
    gives: the exit code, buffered stdout and stderr, atexit handlers. With a non-daemon thread still
    running it does not cut it off: it returns and the normal exit follows."""
    import subprocess

    quick = subprocess.run([sys.executable, "-c", _QUICK_EXIT, "plain", "3"], capture_output=True, text=True,
                           timeout=120)
    assert (quick.returncode, quick.stdout, quick.stderr) == (3, "buffered lineexit handler ran\n", "an error line")
    joined = subprocess.run([sys.executable, "-c", _QUICK_EXIT, "thread", "3"], capture_output=True, text=True,
                            timeout=120)
    assert (joined.returncode, joined.stdout) == (4, "buffered line returned" + "exit handler ran\n")


def test_main_ends_the_process_only_when_it_is_the_program(monkeypatch):
    """`main(argv)` called in-process (tests, scripts) always returns its code."""
    calls = []
    monkeypatch.setattr(cli, "exit_without_teardown", lambda code, command=None: calls.append((code, command)))
    _fake_command(monkeypatch, HettError("no"))
    assert cli.main(["boom"]) == EXIT_REFUSED and calls == []
    monkeypatch.setattr(sys, "argv", ["hett-uav", "boom"])
    assert cli.main() == EXIT_REFUSED and calls == [(EXIT_REFUSED, "boom")]


_TEARDOWN = """
import sys
from hett_uav.cli import exit_without_teardown

class Marker:
    def __del__(self):
        sys.stdout.write("teardown ran")

marker = Marker()  # a module global: collected only by the interpreter's teardown
exit_without_teardown(0, sys.argv[1])
"""


def test_only_torch_processes_and_quick_exit_commands_skip_the_teardown():
    """`sim` (QUICK_EXIT_COMMANDS) ends without the interpreter's teardown even without torch; any other
    command without torch gets the normal exit, teardown included."""
    import subprocess

    def run(command):
        return subprocess.run([sys.executable, "-c", _TEARDOWN, command], capture_output=True, text=True,
                              timeout=60).stdout

    assert "sim" in cli.QUICK_EXIT_COMMANDS
    assert run("sim") == ""
    assert run("data") == "teardown ran"
