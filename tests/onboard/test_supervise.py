"""Supervision (issue 12, items 3-5): a dead thread, a dead child process and SIGINT become an Abort in the
main thread at once; the agent then commands Hold, names the reason, and ends the flight with that outcome."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from test_agent import FRAME, SQUARE, SlowPolicy, make_agent

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_INTERRUPTED
from hett_uav.onboard.outcomes import exit_code
from hett_uav.onboard.supervise import Abort, Supervisor


def test_a_thread_dying_interrupts_the_main_thread_at_once():
    def crash():
        time.sleep(0.05)
        raise RuntimeError("Set changed size during iteration")

    with Supervisor() as sup:
        t0 = time.monotonic()
        threading.Thread(target=crash, name="worker", daemon=True).start()
        with pytest.raises(Abort) as got:
            time.sleep(30.0)
        assert time.monotonic() - t0 < 5.0  # at once, not after the sleep (the margin is for a loaded machine)
    assert got.value.outcome == "thread_died"
    assert "'worker'" in got.value.detail and "RuntimeError: Set changed size" in got.value.detail
    assert sup.tripped is got.value


def test_a_watched_process_killed_interrupts_the_main_thread():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        with Supervisor() as sup:
            sup.watch_process("simulator", proc)
            threading.Timer(0.1, proc.kill).start()
            t0 = time.monotonic()
            with pytest.raises(Abort) as got:
                time.sleep(30.0)
            assert time.monotonic() - t0 < 5.0  # at once, not after the sleep (a loaded machine's margin)
    finally:
        proc.kill()
        proc.wait()
    assert got.value.outcome == "simulator_died" and "killed by SIGKILL" in got.value.detail
    assert f"pid {proc.pid}" in got.value.detail


def test_nothing_is_raised_while_deferred_and_handlers_are_restored():
    before = signal.getsignal(signal.SIGINT)
    with Supervisor() as sup:
        with sup.deferred():
            threading.Thread(target=lambda: 1 / 0, name="late", daemon=True).start()
            time.sleep(0.2)
        assert sup.tripped is not None and sup.tripped.outcome == "thread_died"
    assert signal.getsignal(signal.SIGINT) is before


class BrokenStream:
    """Wraps a FakeVehicle: its setpoint sender raises once the flight is under way (a dead streamer)."""

    def __init__(self, vehicle, after: int):
        self.vehicle, self.after, self.died_at = vehicle, after, None

    def __call__(self, setpoint):
        if len(self.vehicle.setpoints) >= self.after and self.vehicle._mode == (6 << 16):
            self.died_at = time.monotonic()
            raise RuntimeError("injected: the sender broke")
        self._orig(setpoint)


def test_dead_setpoint_thread_holds_names_it_and_ends_within_2_s(vehicle, camera, geo, limits):
    broken = BrokenStream(vehicle, after=60)
    broken._orig = vehicle.send_setpoint
    vehicle.send_setpoint = broken
    with Supervisor() as sup:
        agent, lines = make_agent(vehicle, camera, geo, limits)
        agent.supervisor = sup
        r = agent.fly("to the square", SQUARE, FRAME)
    ended = time.monotonic()
    assert r.outcome == "thread_died" and exit_code(r.outcome) == EXIT_FLIGHT_FAILED
    assert "thread 'setpoints' died: RuntimeError: injected: the sender broke" in r.detail
    assert ended - broken.died_at < 2.0
    assert vehicle.commands[-1] == "mode HOLD"
    assert any("thread_died: thread 'setpoints'" in line for line in lines)


def test_sigint_mid_flight_holds_and_ends_as_interrupted(vehicle, camera, geo, limits):
    def interrupt(step):
        if step == 1:
            os.kill(os.getpid(), signal.SIGINT)

    with Supervisor() as sup:
        agent, lines = make_agent(vehicle, camera, geo, limits, policy=SlowPolicy(0.0, interrupt))
        agent.supervisor = sup
        r = agent.fly("to the square", SQUARE, FRAME)
    assert r.outcome == "interrupted" and exit_code(r.outcome) == EXIT_INTERRUPTED
    assert r.detail == "SIGINT received" and r.steps >= 1
    assert vehicle.commands[-1] == "mode HOLD" and vehicle._mode == (4 << 16) | (3 << 24)
