"""The built-in missions (missions/*.yaml) flown closed loop on the built-in city, as in CI.

HETT missions fly the shipped checkpoint (hett_uav/assets): a missing or renamed one fails them.
"""

from pathlib import Path

import pytest

from hett_uav.onboard.missions import collect_missions, run_mission
from hett_uav.policy.checkpoint import default_checkpoint_path

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]
MISSIONS = collect_missions(Path(__file__).parents[2] / "missions")




@pytest.fixture(scope="module")
def builtin_root():
    from hett_uav.citynav import cache

    return cache.ensure_data(None, progress=False)


@pytest.mark.parametrize("mission", MISSIONS, ids=[m.name for m in MISSIONS])
def test_builtin_mission(mission, builtin_root, tmp_path):
    if mission.policy == "hett" and mission.checkpoint is None:
        assert default_checkpoint_path() is not None, "the shipped HETT checkpoint (hett_uav/assets) is missing"
    r = run_mission(mission, builtin_root, tmp_path)
    assert r.passed, r.reasons
