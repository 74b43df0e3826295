"""How a flight ended: one table of end reasons, what each means and the exit code it gives.

`Agent.fly` returns one of these as `FlightResult.outcome`; `fly`, `mission run`, the summaries and the
mission files all use these names, so a label is always the reason the flight really ended.
"""

from __future__ import annotations

from hett_uav.errors import EXIT_FLIGHT_FAILED, EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, EXIT_OPERATOR

# outcome -> (exit code, what it means to a pilot)
END_REASONS: dict[str, tuple[int, str]] = {
    "arrived": (EXIT_OK, "the policy stopped: it judged the goal reached"),
    "step_limit": (EXIT_INCOMPLETE, "the decision limit ran out before the policy judged the goal reached"),
    "operator_takeover": (EXIT_OPERATOR, "an operator changed the mode; the agent handed over"),
    "failsafe": (EXIT_FLIGHT_FAILED, "the autopilot's failsafe changed the mode; the agent handed over"),
    "telemetry_lost": (EXIT_FLIGHT_FAILED, "telemetry went stale; the agent held (or landed)"),
    "camera_lost": (EXIT_FLIGHT_FAILED, "no fresh camera frame; the agent held"),
    "thread_died": (EXIT_FLIGHT_FAILED, "one of the agent's threads died; the agent commanded Hold and stopped"),
    "simulator_died": (EXIT_FLIGHT_FAILED, "the simulator fly started exited mid-flight; the agent stopped"),
    "interrupted": (EXIT_INTERRUPTED, "SIGINT or SIGTERM; the agent commanded Hold, then wrote its logs"),
}

OUTCOMES = tuple(END_REASONS)


def exit_code(outcome: str) -> int:
    """The exit code of a flight that ended with `outcome` (an unknown outcome is a failed flight)."""
    return END_REASONS.get(outcome, (EXIT_FLIGHT_FAILED, ""))[0]


__all__ = ["END_REASONS", "OUTCOMES", "exit_code", "EXIT_INTERRUPTED"]
