"""Differential conformance: every client scenario runs on sim_bridge and on PX4 SIH; they must agree.

A scenario's observations are compared key by key (scenarios.compare); a key may differ only where
scenarios.DELIBERATE gives the reason, and docs/sim_bridge.md must list that reason in its table.
"""

from __future__ import annotations

import re
from pathlib import Path

import differential_scenarios as S
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.mavlink]

OBSERVED: dict[tuple[str, str], dict] = {}
DOC = Path(__file__).resolve().parents[2] / "docs" / "sim_bridge.md"


@pytest.mark.parametrize("name", list(S.SCENARIOS))
def test_scenario_runs(vehicle, name):
    obs = S.SCENARIOS[name].run(vehicle)
    assert obs and all(isinstance(k, str) for k in obs)
    assert vehicle.alive(), f"{vehicle.name} died during {name}"
    OBSERVED[(vehicle.name, name)] = obs


@pytest.mark.parametrize("name", list(S.SCENARIOS))
def test_vehicles_agree(name):
    missing = [v for v in ("sim_bridge", "px4") if (v, name) not in OBSERVED]
    if "px4" in missing and not _px4_present():
        pytest.skip("PX4 SIH not found")
    assert not missing, f"run test_scenario_runs for {name} first (it did not pass on {missing})"
    rows = S.compare(OBSERVED[("sim_bridge", name)], OBSERVED[("px4", name)], name)
    bad = [r for r in rows if r["status"] not in ("match", "deliberate")]
    assert not bad, "\n".join(f"{r['key']}: sim_bridge {r['sim_bridge']!r} vs PX4 {r['px4']!r} ({r['status']})"
                              for r in bad)


def test_docs_table_lists_every_deliberate_difference():
    text = DOC.read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "deliberate" in ln]
    for scenario, key in S.DELIBERATE:
        pattern = re.compile(rf"^\| {re.escape(scenario)} \(.*?\) \| {re.escape(key)} \|")
        assert any(pattern.match(ln) for ln in rows), f"docs/sim_bridge.md has no row for {scenario} / {key}"


def _px4_present() -> bool:
    from vehicles import px4_run_script

    p = px4_run_script()
    return p is not None and p.exists()
