"""Supervision of the agent's own process: its threads, its child simulator, SIGINT and SIGTERM.

Every thread of the agent matters to the flight (the MAVLink receiver keeps telemetry and takeover
detection going, the streamer keeps Offboard alive). A thread that dies with an exception would
otherwise leave a zombie: the vehicle fails safe, the agent never notices. `Supervisor` turns each of
these into an `Abort` in the main thread, which the flight loop handles like any other end of a flight
(command Hold, say why, write the logs, exit with the outcome's code):

* a thread dies with an exception (`threading.excepthook`)        -> outcome "thread_died"
* a watched child process exits (the simulator `fly` started)     -> outcome "simulator_died"
* SIGINT (Ctrl-C) or SIGTERM                                      -> outcome "interrupted"

The Abort reaches the main thread at once, even while it sleeps or waits on a socket: the supervisor
sends SIGUSR1 to the main thread and the handler raises it. Delivery can be paused (`deferred()`) while
the main thread is already winding a flight down; the reason is then kept in `tripped` for it to read.
A second SIGINT while winding down raises KeyboardInterrupt (the operator insists).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import threading
import time
import traceback
from collections.abc import Iterator

WAKE_SIGNAL = signal.SIGUSR1
POLL_S = 0.05


class Abort(BaseException):
    """Raised in the main thread: the flight must end now. A BaseException, so that no `except
    Exception` on the way swallows it."""

    def __init__(self, outcome: str, detail: str):
        super().__init__(detail)
        self.outcome, self.detail = outcome, detail


def _describe_exit(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"


class Supervisor:
    """Watches threads and child processes of this process; see the module docstring. Use as a context
    manager from the main thread (`with Supervisor() as sup:`); outside the main thread it still records
    deaths (`tripped`) but cannot interrupt anyone."""

    def __init__(self, say=None):
        self.say = say or (lambda text: None)
        self.tripped: Abort | None = None
        self.tripped_at: float | None = None
        self.traceback = ""  # of the thread that died, for the flight's log (stderr stays one line)
        self._delivered = False
        self._defer = 0
        self._lock = threading.Lock()
        self._processes: dict[str, subprocess.Popen] = {}
        self._main = threading.main_thread()
        self._old_hook = None
        self._old_handlers: dict[int, object] = {}
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None

    # --- what is watched ------------------------------------------------------------------------
    def watch_process(self, name: str, proc: subprocess.Popen) -> None:
        """`proc` must keep running until `unwatch_process(name)`; its exit trips the supervisor."""
        with self._lock:
            self._processes[name] = proc

    def unwatch_process(self, name: str) -> None:
        with self._lock:
            self._processes.pop(name, None)

    # --- tripping -------------------------------------------------------------------------------
    def trip(self, outcome: str, detail: str) -> None:
        """Record the first reason the flight must end and interrupt the main thread with it."""
        with self._lock:
            if self.tripped is not None:
                return
            self.tripped = Abort(outcome, detail)
            self.tripped_at = time.monotonic()
            deliver = self._defer == 0 and self._installed
        self.say(f"[agent] {outcome}: {detail}")
        if deliver and threading.current_thread() is not self._main:
            try:
                signal.pthread_kill(self._main.ident, WAKE_SIGNAL)
            except (OSError, ValueError):
                pass

    def check(self) -> None:
        """Raise the pending Abort (once) if there is one and delivery is not deferred."""
        with self._lock:
            if self.tripped is None or self._delivered or self._defer:
                return
            self._delivered = True
            abort = self.tripped
        raise abort

    def child_died(self, grace_s: float = 0.3) -> Abort | None:
        """The Abort of a watched child process that has exited (waiting up to `grace_s` for one to become
        reapable), else None: a lost link or camera right after the simulator died is that death."""
        deadline = time.monotonic() + grace_s
        while True:
            self._poll_processes()
            if self.tripped is not None and self.tripped.outcome.endswith("_died") \
                    and self.tripped.outcome != "thread_died":
                return self.tripped
            with self._lock:
                watching = bool(self._processes)
            if not watching or time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """No Abort is raised inside this block (the caller is ending the flight already)."""
        with self._lock:
            self._defer += 1
        try:
            yield
        finally:
            with self._lock:
                self._defer -= 1

    # --- hooks ----------------------------------------------------------------------------------
    _installed = False

    def _thread_died(self, args) -> None:
        if args.exc_type is SystemExit:
            return
        name = args.thread.name if args.thread is not None else "?"
        where = ""
        tb = args.exc_traceback
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if tb is not None:
            where = f" at {tb.tb_frame.f_code.co_filename.rsplit('/', 1)[-1]}:{tb.tb_lineno}"
        self.traceback = "".join(traceback.format_exception(args.exc_type, args.exc_value, args.exc_traceback))
        self.trip("thread_died", f"thread {name!r} died: {args.exc_type.__name__}: {args.exc_value}{where}")
        if self._old_hook not in (None, threading.__excepthook__):
            self._old_hook(args)  # someone else's hook (a test runner's) still sees it

    def _on_wake(self, signum, frame) -> None:
        self.check()

    def _on_interrupt(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.tripped is not None and (self._delivered or self._defer):
            raise KeyboardInterrupt(f"{name} again while stopping")
        self.trip("interrupted", f"{name} received")
        self.check()

    def _poll_processes(self) -> None:
        with self._lock:
            procs = list(self._processes.items())
        for name, proc in procs:
            rc = proc.poll()
            if rc is not None:
                self.unwatch_process(name)
                self.trip(f"{name}_died", f"the {name} (pid {proc.pid}) {_describe_exit(rc)}")

    def _watch(self) -> None:
        while not self._stop.wait(POLL_S):
            self._poll_processes()

    def __enter__(self) -> Supervisor:
        self._old_hook = threading.excepthook
        threading.excepthook = self._thread_died
        if threading.current_thread() is self._main:
            for sig, handler in ((WAKE_SIGNAL, self._on_wake), (signal.SIGINT, self._on_interrupt),
                                 (signal.SIGTERM, self._on_interrupt)):
                self._old_handlers[sig] = signal.signal(sig, handler)
            self._installed = True
        self._watcher = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._watcher.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=1.0)
        threading.excepthook = self._old_hook
        self._installed = False
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
        self._old_handlers.clear()
