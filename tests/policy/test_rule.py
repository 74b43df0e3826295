"""The training-free rule agent: instruction parsing, the colour + height detector, flights to the
blob."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hett_uav.citynav.formats import Episode
from hett_uav.citynav.navmap import NavFrame
from hett_uav.citynav.raster import MapRaster
from hett_uav.citynav.synth.plan import CAR_COLOURS, ROOF_COLOURS
from hett_uav.citynav.tasks import Benchmark, make_task
from hett_uav.policy.evaluate import run_episodes
from hett_uav.policy.rule import RuleAgent, RulePolicy, detect, look_point, parse_target

GROUND_M, RES_M, SIZE_M = 20.0, 0.1, 200.0
HALL = [[90.0, 110.0], [110.0, 110.0], [110.0, 90.0], [90.0, 90.0]]  # a 20 m landmark at the centre


@pytest.mark.parametrize(
    "text, kind, colour",
    [
        ("The dark blue SUV parked on the street north of Rose Inn.", "Car", "dark blue"),
        ("A blue car east of the Mill, next to a white car.", "Car", "blue"),
        (
            (
                "In the Tesco parking lot, go to the second aisle from the north; the target is "
                "the third vehicle from the west, a red car."
            ),
            "Car",
            "red",
        ),
        (
            "A white van parked in the Red Lion parking lot, between a black car and a grey car.",
            "Car",
            "white",
        ),
        (
            "A low building with a hipped dark grey roof, south of St Mary's.",
            "Building",
            "dark grey",
        ),
        (
            "North of the Hall stands a large office building; its roof is light grey and flat.",
            "Building",
            "light grey",
        ),
        ("The grass playing field west of the Hall.", None, None),
    ],
)
def test_parse_target(text, kind, colour):
    cue = parse_target(text)
    assert (cue.kind, cue.colour) == (kind, colour)
    if kind == "Car":
        assert cue.rgb == CAR_COLOURS[colour]
    elif kind == "Building":
        assert cue.rgb == ROOF_COLOURS[colour]


def _city() -> MapRaster:
    """Grey asphalt with grey road paint at ground level; a grey car (the same colour, 1.5 m high),
    a red and a blue car; a hall (the landmark) with a 12 m white roof."""
    n = int(SIZE_M / RES_M)
    grey = np.array(CAR_COLOURS["grey"], np.uint8)
    rgb = np.empty((n, n, 3), np.uint8)
    rgb[:] = (90, 92, 88)
    height = np.full((n, n), GROUND_M, np.float32)
    rgb[1000:1040, 300:1700] = grey  # a flat stripe of the grey car's colour, on the ground

    def put(x, y, colour, h, w_m=2.0, l_m=4.5):
        r0, c0 = int((SIZE_M - y - l_m / 2) / RES_M), int((x - w_m / 2) / RES_M)
        rgb[r0 : r0 + int(l_m / RES_M), c0 : c0 + int(w_m / RES_M)] = colour
        height[r0 : r0 + int(l_m / RES_M), c0 : c0 + int(w_m / RES_M)] = GROUND_M + h

    put(100.0, 100.0, ROOF_COLOURS["white"], 12.0, 20.0, 20.0)
    put(135.0, 100.0, CAR_COLOURS["blue"], 1.5)
    put(128.0, 85.0, CAR_COLOURS["red"], 1.5)
    put(100.0, 128.0, grey, 1.5)
    return MapRaster("cambridge_block_99", rgb, height, 0.0, SIZE_M, RES_M, GROUND_M)


def _world(instructions_targets):
    tasks = []
    for k, (text, target) in enumerate(instructions_targets):
        traj = [[20.0, 20.0, GROUND_M + 50.0, 0.0, 0.0], [60.0, 60.0, GROUND_M + 50.0, 0.0, 0.0]]
        ep = Episode(
            "cambridge",
            99,
            [k],
            [0],
            [text],
            traj,
            [[*target, GROUND_M]],
            [[*target, GROUND_M + 1.5]],
            1.0,
            1.0,
            "val_unseen",
        )
        tasks.append(make_task(ep, [HALL], 0.0, SIZE_M, GROUND_M))
    return Benchmark.from_parts({"cambridge_block_99": _city()}, {"val_unseen": tasks}), tasks


def test_detector_needs_colour_and_height():
    raster = _city()
    from hett_uav.citynav.render import Renderer

    obs = Renderer(raster).render(100.0, 100.0, GROUND_M + 50.0, 0.0)
    score = detect(obs.rgb, obs.depth_m, 50.0, parse_target("the grey car"))
    ys, xs = np.nonzero(score > 0.5)
    # only the raised grey car (28 m north = image up), not the grey stripe on the ground (at y = 98
    # m)
    assert len(ys) > 0
    fwd = 50.0 - (ys.mean() + 0.5) * 100.0 / 224
    left = 50.0 - (xs.mean() + 0.5) * 100.0 / 224
    assert fwd == pytest.approx(0.0, abs=3.0) and left == pytest.approx(28.0, abs=3.0)
    assert detect(obs.rgb, obs.depth_m, 50.0, parse_target("the park")) is None


def test_rule_agent_flies_to_the_described_car_not_its_neighbours():
    world, tasks = _world(
        [
            ("The blue car east of the Hall.", (135.0, 100.0)),
            ("A red car south-east of the Hall.", (128.0, 85.0)),
            ("The grey car north of the Hall.", (100.0, 128.0)),
            ("The playing field west of the Hall.", (60.0, 100.0)),
        ]
    )
    res = run_episodes(RuleAgent(), world, tasks, batch_size=4)
    for r in res[:3]:
        assert r["ne_m"] < 3.0 and r["end_reason"] == "stop", r["predictions"]
        assert [p["stage"] for p in r["predictions"]][-3:] in (
            ["fine", "fine", "stop"],
            ["coarse", "fine", "stop"],
        )
    # no colour cue: it stops where it looks first, 25 m past the hall's west edge
    assert res[3]["trajectory"][-1][:2] == pytest.approx([65.0, 100.0], abs=0.5)
    assert res[3]["predictions"][-1]["cue"] == "none"


def test_rule_policy_has_the_onboard_policy_interface():
    p = RulePolicy()
    frame = NavFrame(0.0, SIZE_M, GROUND_M)
    p.reset("The blue car east of the Hall.", [HALL], frame=frame)
    assert look_point("The blue car east of the Hall.", [HALL], 25.0) == pytest.approx(
        (135.0, 100.0)
    )
    d = p.step(None, (20.0, 20.0, GROUND_M + 50.0, 0.0))
    assert (
        d.stage == "coarse"
        and not d.stop
        and math.hypot(d.target_xy_map[0] - 20, d.target_xy_map[1] - 20) == pytest.approx(50.0)
    )
    with pytest.raises(RuntimeError):
        RulePolicy().step(None, (0.0, 0.0, 70.0, 0.0))
    # a vehicle that stops within its accept radius (3 m off the look point) is there: it looks, not
    # re-steps
    from hett_uav.citynav.render import Renderer

    pose = (137.0, 102.0, GROUND_M + 50.0, 0.0)
    d = p.step(Renderer(_city()).render(*pose), pose)
    assert (
        d.stage in ("fine", "stop")
        and math.hypot(d.goal_xy_map[0] - 135.0, d.goal_xy_map[1] - 100.0) < 1.5
    )


def test_fly_loads_the_rule_policy_without_a_checkpoint():
    from types import SimpleNamespace

    from hett_uav.onboard.cli_fly import load_policy

    policy, name, label = load_policy(SimpleNamespace(policy="rule", threads=1, checkpoint=None))
    assert isinstance(policy, RulePolicy) and name == "rule" and "training-free" in label
