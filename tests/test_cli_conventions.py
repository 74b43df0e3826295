"""`hett-uav` conventions a user relies on: help shows defaults, parsing imports nothing heavy, errors
are one line, every data command takes --data. (The speed of `--help` is in bench/bench_cli_help.py.)"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from hett_uav.cli import COMMANDS, build_parser, main

HEAVY = ("torch", "cv2", "pyproj", "sim_bridge.vehicle", "matplotlib")


def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                for deeper_name, deeper in _subparsers(sub):
                    yield f"{name} {deeper_name}", deeper


@pytest.mark.parametrize("argv", [[]] + [[name] for name in COMMANDS] + [["data", "synth"], ["data", "info"]])
def test_help_imports_no_heavy_module(argv):
    """`hett-uav [COMMAND] --help` parses without torch, cv2, pyproj or the simulator (lazy imports)."""
    code = ("import contextlib, io, sys\n"
            "from hett_uav.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            f"        main({argv + ['--help']!r})\n"
            "    except SystemExit:\n"
            "        pass\n"
            f"print([m for m in {HEAVY!r} if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"hett-uav {' '.join(argv)} --help imported {out.stdout.strip()}"


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_help_shows_the_defaults(command):
    """Each option with a default shows it in --help (argparse's own or the help text's)."""
    parser = build_parser(command)
    sub = dict(_subparsers(parser))[command]
    parsers = [(command, sub)] + [(f"{command} {n}", p) for n, p in _subparsers(sub)]
    missing = []
    for name, p in parsers:
        fmt = p._get_formatter()
        for action in p._actions:
            if (not action.option_strings or action.help == argparse.SUPPRESS or action.nargs == 0
                    or action.default in (None, False, [], argparse.SUPPRESS)):
                continue
            text = fmt._expand_help(action) if action.help else ""
            if "default" not in text.lower():
                missing.append(f"{name} {action.option_strings[0]}")
    assert not missing, f"options whose --help does not show the default: {missing}"


def test_sim_help_shows_its_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["sim", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: 14540)" in out and "(default: 1.0)" in out


def test_a_parse_error_is_one_line(capsys):
    with pytest.raises(SystemExit) as info:
        main(["fly", "--bogus-flag"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "usage:" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("hett-uav fly: error: unrecognized arguments: --bogus-flag")


@pytest.mark.parametrize("action", ["info", "landmarks", "render", "show", "audit"])
def test_every_data_command_takes_data(action):
    args = build_parser("data").parse_args(["data", action, "--data", "/some/root"]
                                           + (["--out", "x.png"] if action in ("render", "show") else []))
    assert args.data == "/some/root"


def test_data_landmarks_lists_every_named_landmark(tmp_path, capsys):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "onboard"))
    from tinycity import BUILDINGS, MAP, make_tiny_city

    root = make_tiny_city(tmp_path / "tiny")
    assert main(["data", "landmarks", "--data", str(root), "--map", MAP]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name, *_ in BUILDINGS.values()) and f"{MAP}: {len(BUILDINGS)} named" in out
    assert main(["data", "landmarks", str(root), "--json"]) == 0  # the positional root still works
    rows = json.loads(capsys.readouterr().out)
    assert sorted(r["name"] for r in rows) == sorted(b[0] for b in BUILDINGS.values())
    assert main(["data", "landmarks", "--data", str(root), "--map", "nowhere_block_9"]) == 2
