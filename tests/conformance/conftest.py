"""Fixtures of the differential suite: one vehicle at a time, sim_bridge then PX4 SIH, per module."""

from __future__ import annotations

import pytest
from vehicles import px4_run_script, start_px4, start_sim_bridge

VEHICLES = ("sim_bridge", "px4")


@pytest.fixture(scope="module", params=VEHICLES)
def vehicle(request):
    """A started vehicle (module scope: pytest runs every test of one vehicle, then the next)."""
    if request.param == "px4":
        script = px4_run_script()
        if script is None or not script.exists():
            pytest.skip("PX4 SIH not found: set HETT_UAV_PX4_SIH or put shared/ (autopilots/px4-sih) beside the repo")
        v = start_px4()
    else:
        v = start_sim_bridge()
    try:
        yield v
    finally:
        v.stop()
