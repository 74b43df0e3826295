"""The built-in missions (missions/*.yaml) flown closed loop on the built-in city, as in CI.

HETT missions need the shipped checkpoint; they are skipped (with the reason) until one is installed.
"""

from pathlib import Path

import pytest

from hett_uav.onboard.missions import collect_missions, run_mission

pytestmark = [pytest.mark.mavlink, pytest.mark.slow]
MISSIONS = collect_missions(Path(__file__).parents[2] / "missions")


def _shipped_checkpoint():
    from hett_uav.policy import checkpoint

    finder = getattr(checkpoint, "default_checkpoint_path", None)
    path = finder() if finder is not None else None
    return path if path is not None and Path(path).exists() else None


@pytest.fixture(scope="module")
def builtin_root():
    from hett_uav.citynav import cache

    return cache.ensure_data(None, progress=False)


@pytest.mark.parametrize("mission", MISSIONS, ids=[m.name for m in MISSIONS])
def test_builtin_mission(mission, builtin_root, tmp_path):
    if mission.policy == "hett" and mission.checkpoint is None and _shipped_checkpoint() is None:
        pytest.skip("no shipped HETT checkpoint installed (hett_uav.policy.checkpoint.default_checkpoint_path)")
    r = run_mission(mission, builtin_root, tmp_path)
    assert r.passed, r.reasons
