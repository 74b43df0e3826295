"""The grounding memory (policy/history.py): candidates in the map frame, and a target that leaves the
view and is returned to."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hett_uav.citynav.navmap import NavFrame
from hett_uav.citynav.raster import MapRaster
from hett_uav.citynav.render import Renderer
from hett_uav.citynav.synth.plan import CAR_COLOURS
from hett_uav.policy.history import Candidate, GroundingMemory, view_attention_map, view_peaks
from hett_uav.policy.model import HettModel, preprocess_view
from hett_uav.policy.policy import Policy, PolicyConfig, PolicyInputError
from hett_uav.policy.rule import RuleConfig, RulePolicy
from hett_uav.policy.text import Vocabulary

from .conftest import make_obs, tiny_config

GROUND_M, RES_M, SIZE_M = 20.0, 0.5, 400.0
AGL_M = 50.0
CAR_XY = (60.0, 330.0)
NET_GOAL_XY = (60.0, 298.0)  # the network's g_t, pinned: 32 m from the car (a miss), within memory_radius_m
HALL = [[40.0, 350.0], [50.0, 350.0], [50.0, 340.0], [40.0, 340.0]]
TEXT = "the red car parked south-east of the hall"


def _city() -> MapRaster:
    """Grey ground, one red car (1.5 m high) at CAR_XY, and a red stripe painted on the ground (the
    height cue keeps it out)."""
    n = int(SIZE_M / RES_M)
    rgb = np.empty((n, n, 3), np.uint8)
    rgb[:] = (90, 92, 88)
    height = np.full((n, n), GROUND_M, np.float32)
    r0, c0 = int((SIZE_M - CAR_XY[1] - 2.25) / RES_M), int((CAR_XY[0] - 1.0) / RES_M)
    rgb[r0: r0 + 9, c0: c0 + 4] = CAR_COLOURS["red"]
    height[r0: r0 + 9, c0: c0 + 4] = GROUND_M + 1.5
    rgb[600:610, 100:700] = CAR_COLOURS["red"]
    return MapRaster("birmingham_block_1", rgb, height, 0.0, SIZE_M, RES_M, GROUND_M)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(_city())


FRAME = NavFrame(x_min=0.0, y_max=SIZE_M, ground_level_m=GROUND_M)


def _bearing_err_deg(from_xy, to_xy, yaw_rad) -> float:
    b = math.atan2(to_xy[1] - from_xy[1], to_xy[0] - from_xy[0])
    return abs(math.degrees(math.atan2(math.sin(b - yaw_rad), math.cos(b - yaw_rad))))


def _fly_see_leave_return(renderer, memory: str):
    """See the car 20 m ahead, fly the commanded step, get pushed 150 m east (the car out of view),
    decide again. Returns the three decisions and the pose after the push."""
    torch.manual_seed(0)
    model = HettModel(tiny_config(), Vocabulary.build([TEXT])).eval()
    with torch.no_grad():  # g_t = NET_GOAL_XY whatever the tokens
        model.goal_head[-1].weight.zero_()
        model.goal_head[-1].bias.copy_(torch.logit(torch.tensor(FRAME.xy_to_unit(*NET_GOAL_XY))))
    from hett_uav.policy.rule import ColourDetector

    detector = ColourDetector() if memory == "detector" else None
    policy = Policy(model, PolicyConfig(memory=memory), detector=detector)
    policy.reset(TEXT, [HALL], frame=FRAME)
    z = GROUND_M + AGL_M
    pose = (CAR_XY[0], CAR_XY[1] - 20.0, z, math.pi / 2)
    d1 = policy.step(renderer.render(*pose), pose)
    pose = (*d1.target_xy_map, z, d1.target_yaw_rad)
    d2 = policy.step(renderer.render(*pose), pose)
    pushed = (CAR_XY[0] + 150.0, CAR_XY[1] - 40.0, z, 0.0)
    obs = renderer.render(*pushed)
    assert float(np.abs(obs.rgb.astype(int) - CAR_COLOURS["red"]).sum(-1).min()) > 30  # no red in view
    d3 = policy.step(obs, pushed)
    return d1, d2, d3, pushed


def test_target_left_the_view_and_the_policy_flies_back_to_it(renderer):
    d1, d2, d3, pushed = _fly_see_leave_return(renderer, "detector")
    assert d1.goal_source == "memory" and math.dist(d1.goal_xy_map, CAR_XY) < 2.0
    assert d2.stage == "fine"  # arrived at the car: the fine stage took over
    assert d3.goal_source == "memory" and d3.stage == "coarse"  # pushed away: back to the remembered car
    assert math.dist(d3.goal_xy_map, CAR_XY) < 2.0
    assert _bearing_err_deg(pushed, CAR_XY, d3.target_yaw_rad) < 2.0
    assert math.dist(d3.target_xy_map, CAR_XY) < math.dist(pushed[:2], CAR_XY) - 45.0


def test_without_the_memory_the_pushed_policy_flies_to_its_own_goal(renderer):
    """The same flight with the memory off: back to the network's g_t, 32 m from the car (a miss)."""
    d1, _, d3, pushed = _fly_see_leave_return(renderer, "off")
    assert d1.goal_source == d3.goal_source == "model"
    assert math.dist(d3.goal_xy_map, NET_GOAL_XY) < 0.01 and math.dist(d3.goal_xy_map, CAR_XY) > 20.0
    assert _bearing_err_deg(pushed, CAR_XY, d3.target_yaw_rad) > 8.0


def test_rule_agent_falls_back_to_a_blob_seen_on_the_way(renderer):
    """The look point's view has no red car, but the car was in view on the way there: with the memory
    the rule flies back to it; without, it stops at the look point."""
    z = GROUND_M + AGL_M
    landmark = [[c[0] + 90.0, c[1] - 5.0] for c in HALL]  # look point 90 m east of the car's landmark
    out = {}
    for mem in (True, False):
        p = RulePolicy(RuleConfig(memory=mem))
        p.reset("the red car parked beside the hall", [landmark], frame=FRAME)
        look = p._look
        pose = (CAR_XY[0] - 10.0, CAR_XY[1] - 5.0, z, 0.0)
        decisions = []
        for _ in range(8):
            d = p.step(renderer.render(*pose), pose)
            decisions.append(d)
            if d.stop:
                break
            pose = (*d.target_xy_map, z, d.target_yaw_rad)
        out[mem] = (decisions, pose)
    assert math.dist(look, CAR_XY) > 60.0
    decisions, pose = out[False]
    assert decisions[-1].stop and math.dist(pose[:2], look) < 6.0
    decisions, pose = out[True]
    assert any(d.stage == "fine" for d in decisions)
    assert math.dist(pose[:2], CAR_XY) < 3.0


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0])
def test_memory_places_a_view_peak_in_the_map_frame(yaw_deg):
    """A peak at a known pixel of a 56 x 56 map lands at the map point (forward, left) from the pose."""
    yaw = math.radians(yaw_deg)
    half = 50.0
    score = np.zeros((56, 56), np.float32)
    score[10, 40] = 1.0  # row 10 from the top (forward), col 40 (right of centre)
    fwd = half * (1 - 21 / 56)
    left = half * (1 - 81 / 56)
    pose = (100.0, 200.0, 70.0, yaw)
    mem = GroundingMemory()
    mem.observe(score, pose, half)
    (c,) = mem.candidates
    want = (100.0 + fwd * math.cos(yaw) - left * math.sin(yaw), 200.0 + fwd * math.sin(yaw) + left * math.cos(yaw))
    assert math.dist(c.xy_map, want) < 1e-6
    assert 20.0 < math.hypot(fwd, left) < 40.0  # an offset an 82 m history cell could not hold


def test_a_second_look_merges_and_a_vanished_peak_loses_its_score():
    half = 50.0
    mem = GroundingMemory(merge_m=8.0)
    a = np.zeros((56, 56), np.float32)
    a[20, 20] = 0.9
    mem.observe(a, (0.0, 0.0, 50.0, 0.0), half)
    b = np.zeros((56, 56), np.float32)
    b[20, 21] = 0.7  # the same place, one cell (1.8 m) over: one candidate, the latest score
    mem.observe(b, (0.0, 0.0, 50.0, 0.0), half)
    assert len(mem) == 1 and mem.candidates[0].score == pytest.approx(0.7) and mem.candidates[0].looks == 2
    mem.observe(np.zeros((56, 56), np.float32), (0.0, 0.0, 50.0, 0.0), half)  # looked again: nothing there
    assert mem.candidates[0].score == 0.0 and mem.best() is None
    c = np.zeros((56, 56), np.float32)
    c[5, 5] = 0.5
    mem.observe(c, (500.0, 0.0, 50.0, 0.0), half)  # elsewhere: the first candidate is out of view, kept
    assert len(mem) == 2 and mem.best().score == pytest.approx(0.5)


def test_best_candidate_stays_near_the_given_goal():
    mem = GroundingMemory()
    mem.candidates = [Candidate((0.0, 0.0), 0.9, 0, 0), Candidate((100.0, 0.0), 0.5, 0, 0),
                      Candidate((120.0, 0.0), 0.3, 0, 0)]
    assert mem.best().xy_map == (0.0, 0.0)
    assert mem.best(near_xy=(110.0, 0.0), radius_m=50.0).xy_map == (100.0, 0.0)
    assert mem.best(near_xy=(118.0, 0.0), sigma_m=5.0, radius_m=50.0).xy_map == (120.0, 0.0)
    assert mem.best(min_score=0.4, near_xy=(200.0, 0.0), radius_m=50.0) is None


def test_view_peaks_keep_apart_and_find_a_plateau_centre():
    s = np.zeros((100, 100), np.float32)
    s[10:15, 12:17] = 1.0  # a plateau, centre (12, 14)
    s[60, 60] = 0.5
    s[61, 61] = 0.4  # too close to the 0.5 peak
    peaks = view_peaks(s, 50.0, k=5, min_score=0.0, sep_m=6.0)
    assert [p[2] for p in peaks] == [1.0, 0.5]
    assert peaks[0][0] == pytest.approx(50.0 * (1 - 25 / 100)) and peaks[0][1] == pytest.approx(50.0 * (1 - 29 / 100))


def test_model_source_is_hetts_own_view_attention(model):
    """memory='model' reads the instruction query's attention over the 7 x 7 cells: the same q and k as
    the view attention computes (captured from its layers), a distribution over the cells per view."""
    cap = {}
    model.view_attn.q.register_forward_hook(lambda m, i, o: cap.__setitem__("q", o))
    model.view_attn.kv.register_forward_hook(lambda m, i, o: cap.__setitem__("kv", o))
    tokens = model.text.tokenize(["fly to the red car", "the grey roof"])
    obs = [make_obs(1), make_obs(2)]
    view = preprocess_view(torch.from_numpy(np.stack([o.rgb for o in obs])),
                           torch.from_numpy(np.stack([o.depth_m for o in obs])))
    with torch.no_grad():
        e, e_mask = model.encode_instruction(tokens)
        o = model.encode_views(view)
        model.encode_view(None, e, e_mask, features=o)
        q_ref, k_ref = cap["q"].clone(), cap["kv"][..., : model.config.d_model].clone()
        att = view_attention_map(model.view_attn, o, e, e_mask)
    nh = model.config.n_head
    hd = model.config.d_model // nh
    q = q_ref.view(2, 1, nh, hd).transpose(1, 2)
    k = k_ref.view(2, 49, nh, hd).transpose(1, 2)
    want = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), -1).mean(1).view(2, 7, 7)
    assert att.shape == (2, 7, 7)
    torch.testing.assert_close(att, want)
    torch.testing.assert_close(att.sum((1, 2)), torch.ones(2))


def test_model_memory_stores_candidates_inside_the_view(model, frame):
    policy = Policy(model, PolicyConfig(memory="model"))
    policy.reset("fly to the red car", [], frame=frame)
    pose = (50.0, 100.0, 60.0, 0.3)
    policy.step(make_obs(3), pose)
    mem = policy._batch._episodes[0].memory
    assert 1 <= len(mem) <= 3
    for c in mem.candidates:
        assert math.dist(c.xy_map, pose[:2]) <= 50.0 * math.sqrt(2)


def test_memory_setting_is_checked(model):
    from hett_uav.policy.policy import PolicyBatch
    from hett_uav.policy.rule import ColourDetector

    with pytest.raises(PolicyInputError, match="memory must be one of"):
        PolicyConfig(memory="yes")
    with pytest.raises(PolicyInputError, match="memory 'off' takes no detector"):
        PolicyBatch(model, PolicyConfig(), detector=ColourDetector())
    with pytest.raises(PolicyInputError, match="needs a detector"):
        PolicyBatch(model, PolicyConfig(memory="detector"))


def test_eval_memory_flag_is_checked_per_agent():
    from hett_uav.errors import HettError
    from hett_uav.policy.cli_eval import load_agent

    with pytest.raises(HettError, match="does not apply to --agent random"):
        load_agent("random", None, memory="on")
    with pytest.raises(HettError, match="one of off, model, colour"):
        load_agent("hett", None, memory="on")
    agent, _ = load_agent("rule", None, memory="on")
    assert agent.config.memory


def test_model_memory_reads_the_view_path_heatmap_when_hett_has_one(vocab, frame):
    """With view_path on, memory='model' stores the view path's heatmap peak (here pinned to one cell)."""
    torch.manual_seed(0)
    model = HettModel(tiny_config(view_path=True), vocab).eval()
    g = model.viewpath.config.grid
    cell = 10 * g + 40  # row 10 (ahead), col 40 (right of centre)

    def pinned(view, alt_agl_m, tokens):
        logits = torch.full((view.shape[0], g * g), -20.0)
        logits[:, cell] = 20.0
        return logits

    model.encode_heatmap = pinned
    policy = Policy(model, PolicyConfig(memory="model"))
    policy.reset("fly to the red car", [], frame=frame)
    pose = (50.0, 100.0, 60.0, 0.0)  # 50 m above the frame's 10 m ground, facing east
    policy.step(make_obs(4), pose)
    (c,) = policy._batch._episodes[0].memory.candidates
    fwd, left = 50.0 * (1 - 21 / g), 50.0 * (1 - 81 / g)
    assert math.dist(c.xy_map, (50.0 + fwd, 100.0 + left)) < 1e-3 and c.score > 0.99


def test_fly_memory_flag_gives_the_onboard_policy_the_colour_memory():
    """`fly --memory colour`: the onboard HETT Policy gets the colour detector's memory (camera frames only)."""
    import argparse

    from hett_uav.errors import HettError
    from hett_uav.onboard.cli_fly import add_arguments, load_requested_policy, policy_request
    from hett_uav.policy.history import DetectorGrounding, ModelGrounding

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--memory", "colour"])
    req = policy_request(args)
    assert req.memory == "colour" and "memory colour" in req.label
    policy = load_requested_policy(req)
    assert isinstance(policy._batch.grounding, DetectorGrounding) and policy.config.memory == "detector"
    assert load_requested_policy(policy_request(p.parse_args(["--policy", "rule", "--memory", "colour"]))).config.memory
    # without --memory the checkpoint's own memory (the shipped default's: off); model: its view path's heatmap
    default = load_requested_policy(policy_request(p.parse_args([])))
    assert default.config.memory == "off" and default._batch.grounding is None
    model = load_requested_policy(policy_request(p.parse_args(["--memory", "model"])))
    assert model.config.memory == "model" and isinstance(model._batch.grounding, ModelGrounding)
    assert load_requested_policy(policy_request(p.parse_args(["--memory", "off"])))._batch.grounding is None
    with pytest.raises(HettError, match="needs HETT's view path"):
        policy_request(p.parse_args(["--policy", "rule", "--memory", "model"]))
    with pytest.raises(HettError, match="not scripted"):
        policy_request(p.parse_args(["--policy", "scripted", "--memory", "colour"]))


def test_memory_goal_keeps_its_candidate_unless_another_is_clearly_better(model, frame):
    from hett_uav.policy.rule import ColourDetector

    policy = Policy(model, PolicyConfig(memory="detector"), detector=ColourDetector())
    policy.reset("the red car", [], frame=frame)
    batch = policy._batch
    ep = batch._episodes[0]
    a, b = Candidate((0.0, 0.0), 0.5, 0, 0), Candidate((30.0, 0.0), 0.6, 0, 0)
    ep.memory.candidates = [a]
    assert batch._memory_goal(ep, (15.0, 0.0)) is a
    ep.memory.candidates = [a, b]
    assert batch._memory_goal(ep, (15.0, 0.0)) is a  # 0.6 < 1.5 x 0.5: stays
    b.score = 0.8
    assert batch._memory_goal(ep, (15.0, 0.0)) is b  # 0.8 >= 0.75: switches
