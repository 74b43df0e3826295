"""The `hett-uav` command: one entry point, one module per subcommand, imported only when used."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from pathlib import Path

# subcommand -> (module, one-line help). Each module has `add_arguments(parser)` and `run(args) -> int`.
COMMANDS: dict[str, tuple[str, str]] = {
    "data": ("hett_uav.citynav.cli", "CityNav data: synth, info, render, show, audit"),
    "sim": ("sim_bridge.cli", "run the software vehicle (MAVLink autopilot + CityNav camera)"),
    "camera": ("sim_bridge.cli_camera", "CityNav camera riding an external autopilot (PX4 SITL): --follow URL"),
    "train": ("hett_uav.policy.cli_train", "train HETT (DAgger) or a baseline"),
    "pretrain-visual": ("hett_uav.policy.cli_pretrain",
                        "pretrain the CPU Darknet on training-map views (colour layout)"),
    "train-viewpath": ("hett_uav.policy.cli_viewpath",
                       "train the view path (target heatmap) HETT's fine stage reads (train --view-path-init)"),
    "eval": ("hett_uav.policy.cli_eval", "evaluate an agent on a split"),
    "tune-stop": ("hett_uav.policy.cli_tune_stop",
                  "choose a HETT checkpoint's stop threshold on a whole validation split"),
    "plot": ("hett_uav.policy.cli_plot", "draw an evaluated episode on the orthophoto"),
    "fly": ("hett_uav.onboard.cli_fly", "fly a vehicle to a goal described in plain language"),
    "mission": ("hett_uav.onboard.cli_mission", "run scripted missions closed loop"),
}


def _available() -> dict[str, tuple[str, str]]:
    """The subcommands whose top-level package is installed (found without importing it)."""
    out = {}
    for name, (module, help_text) in COMMANDS.items():
        if importlib.util.find_spec(module.partition(".")[0]) is not None:
            out[name] = (module, help_text)
    return out


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default, unless the help already names one."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text.lower() or not action.option_strings or action.default is None
                or action.default is False or action.default == argparse.SUPPRESS
                or action.default == [] or action.nargs == 0):
            return text
        return text + " (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """Errors are one line naming the problem and where help is; no usage dump first."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def _add_action(self, action):
        if action.help is None and action.option_strings and action.nargs != 0 and action.default not in (
                None, False, [], argparse.SUPPRESS):
            action.help = "(default: %(default)s)"  # an option without help still shows its default
        return super()._add_action(action)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only the subcommand named by `only` is imported (none for `hett-uav --help`)."""
    parser = Parser(prog="hett-uav", description=__doc__)
    from hett_uav import __version__

    parser.add_argument("--version", action="version", version=f"hett-uav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in _available().items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only == name:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def write_traceback(command: str | None, argv: list[str]) -> Path:
    """Write the traceback of the exception being handled to a file in the temp folder; its path."""
    import tempfile
    import time
    import traceback

    from hett_uav.io import atomic_write

    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    path = Path(tempfile.gettempdir()) / f"hett-uav-{command or 'main'}-{stamp}-{os.getpid()}.traceback.txt"
    with atomic_write(path) as f:
        f.write(f"hett-uav {' '.join(argv)}\n\n")
        f.write(traceback.format_exc())
    return path


#: commands that write no files of their own, ended without the teardown even without torch (the
#: simulator `fly` starts: `fly` waits for it to exit before it writes its summary)
QUICK_EXIT_COMMANDS = {"sim"}


def exit_without_teardown(code: int, command: str | None = None) -> None:
    """End a finished `hett-uav` process now, without the interpreter's teardown, when torch was
    imported (unloading it takes 0.5-1 s after the work is done) or the command is in
    QUICK_EXIT_COMMANDS. Exit handlers still run and stdout/stderr are flushed; a process with a live
    non-daemon thread, or neither, returns and exits normally."""
    import threading

    if "torch" not in sys.modules and command not in QUICK_EXIT_COMMANDS:
        return
    if any(t.is_alive() and not t.daemon and t is not threading.main_thread() for t in threading.enumerate()):
        return
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    """Run one command; as the program itself (`argv` None: the process's own command line) it may end
    the process without the interpreter's teardown once the command is done."""
    words = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in words if not a.startswith("-")), None)  # the command, if one is named
    code = _main(words, first)
    if argv is None:
        exit_without_teardown(code, first)
    return code


def _main(argv: list[str], first: str | None) -> int:
    from hett_uav.errors import (
        EXIT_BROKEN_PIPE,
        EXIT_INTERNAL,
        EXIT_INTERRUPTED,
        EXIT_OK,
        EXIT_REFUSED,
        HettError,
    )

    only = first if first in COMMANDS else None
    parser = build_parser(only)
    args, extra = parser.parse_known_args(argv)
    if extra:
        prog = f"hett-uav {args.command}" if getattr(args, "command", None) else "hett-uav"
        Parser(prog=prog).error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "_run", None):
        parser.print_help()
        return EXIT_OK if args.command is None else EXIT_REFUSED
    try:
        return int(args._run(args) or EXIT_OK)
    except HettError as exc:
        print(f"hett-uav {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # not a bug: stdout's reader is gone; later writes to it go nowhere
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):  # no file descriptor behind sys.stdout
            pass
        return EXIT_BROKEN_PIPE
    except Exception as exc:  # a bug: one line naming it, the traceback in a file
        try:
            where = f"traceback in {write_traceback(args.command, argv)}"
        except OSError as write_exc:
            where = f"no traceback file ({write_exc})"
        print(f"hett-uav {args.command}: internal error: {type(exc).__name__}: {exc} ({where})",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
