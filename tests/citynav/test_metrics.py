"""The benchmark's metrics (citynav.metrics): per episode on hand-computed trajectories, and the one
`summarise` the evaluator, training's validation and the benches use."""

import json
import math

import numpy as np
import pytest

from hett_uav.citynav import metrics as M


def test_metric_functions_by_hand():
    goal = (0.0, 0.0)
    assert M.navigation_error((3.0, 4.0), goal) == 5.0
    assert M.success((12.0, 16.0), goal) and not M.success((12.0, 16.01), goal)  # 20 m is a success
    assert M.oracle_success([(100, 0), (15, 0), (50, 0)], goal) and not M.oracle_success([(100, 0), (21, 0)], goal)
    assert M.path_length([(0, 0), (3, 4), (3, 10)]) == 11.0
    assert M.spl(True, 150.0, 100.0) == pytest.approx(100 / 150)
    assert M.spl(True, 80.0, 100.0) == 1.0  # l < l*: capped by max(l, l*)
    assert M.spl(False, 100.0, 100.0) == 0.0
    assert M.spl(True, 0.0, 0.0) == 0.0


def test_episode_results_and_summary(tmp_path):
    g = (100.0, 0.0, 10.0)
    # A: straight to 10 m short of the goal, 50 m above it: success (2-D), fails in 3-D
    a = M.EpisodeResult(("m", 1, 0), "val_seen", [(0, 0, 60), (50, 0, 60), (90, 0, 60)], g, "easy")
    # B: passes 10 m from the goal, overshoots to 130, comes back to 125: 25 m off, oracle success only
    b = M.EpisodeResult(("m", 2, 0), "val_seen", [(0, 0, 10), (110, 0, 10), (130, 0, 10), (125, 0, 10)], g,
                        "hard")
    # C: wanders away: only oracle success
    c = M.EpisodeResult(("m", 3, 0), "val_seen", [(0, 0, 10), (95, 0, 10), (0, 100, 10)], g, "hard")
    assert (a.ne, a.success, a.oracle_success) == (10.0, True, True)
    assert a.spl == pytest.approx(100.0 / 100.0)  # l = 90 < l* = 100
    assert a.success_3d is False and a.ne_3d == pytest.approx(math.hypot(10, 50))
    assert (b.ne, b.success, b.oracle_success, b.path_length) == (25.0, False, True, 135.0)
    assert c.ne == pytest.approx(math.hypot(100, 100)) and c.oracle_success and c.spl == 0.0
    s = M.by_split([a, b, c], M.diagnostic_3d)
    allm = s["val_seen"]["all"]
    assert allm["n"] == 3
    assert allm["sr_pct"] == pytest.approx(100 / 3) and allm["osr_pct"] == 100.0
    assert allm["ne_m"] == pytest.approx((10 + 25 + math.hypot(100, 100)) / 3)
    assert allm["spl_pct"] == pytest.approx(100 / 3)
    assert allm["sr_se_pct"] == pytest.approx(100 * math.sqrt(2 / 9 / 3))
    assert allm["sr_3d_pct"] == 0.0 and "sr_3d_pct" not in M.summarise([a, b, c])["all"]  # only when asked
    d = M.EpisodeResult(("m", 4, 0), "val_seen", [(0, 0, 60), (95, 0, 25)], g, "easy")  # 15.8 m off in 3-D
    assert d.success_3d and M.diagnostic_3d([a.record(), d.record()]) == pytest.approx(
        {"ne_3d_m": (a.ne_3d + d.ne_3d) / 2, "sr_3d_pct": 50.0})
    assert allm["end_reasons"]["stop"] == 3  # records without an end reason count as stops
    assert s["val_seen"]["easy"]["n"] == 1 and s["val_seen"]["hard"]["n"] == 2 and "medium" not in s["val_seen"]
    assert M.summarise([a, b, c]) == M.summarise([r.record() for r in (a, b, c)])
    table = M.format_table(s["val_seen"])
    assert "33.33 +- 27.22" in table and "100.00 +- 0.00" in table and "3-D diag. SR 0.00 %" in table
    M.write_summary(tmp_path / "m.json", s, [a, b, c])
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["metrics"]["val_seen"]["all"]["n"] == 3 and len(doc["episodes"]) == 3
    assert doc["episodes"][1]["ne_m"] == 25.0
    with pytest.raises(ValueError, match="no logged positions"):
        M.EpisodeResult(("m", 4, 0), "val_seen", [], g)


def test_episode_metrics_and_summary_by_difficulty():
    traj = [(0.0, 0.0, 60.0, 0.0), (30.0, 0.0, 60.0, 0.0), (30.0, 40.0, 60.0, 0.0)]
    m = M.episode_metrics(traj, (30.0, 25.0))
    assert m["ne_m"] == pytest.approx(15.0) and m["success"] == 1.0 and m["oracle_success"] == 1.0
    assert m["path_length_m"] == pytest.approx(70.0)
    assert m["spl"] == pytest.approx(math.hypot(30, 25) / 70.0)
    rows = M.summarise([dict(m, difficulty="easy"), dict(M.episode_metrics(traj, (300.0, 0.0)), difficulty="hard")])
    assert rows["all"]["sr_pct"] == 50.0 and rows["easy"]["sr_pct"] == 100.0 and rows["hard"]["sr_pct"] == 0.0
    assert "medium" not in rows


def test_summary_standard_errors_and_end_reasons():
    """SR's standard error is 100 sqrt(p (1 - p) / n); end reasons fall into stop / step limit / left map."""
    ok = {"ne_m": 5.0, "success": 1.0, "oracle_success": 1.0, "spl": 0.5}
    bad = {"ne_m": 95.0, "success": 0.0, "oracle_success": 1.0, "spl": 0.0}
    eps = ([dict(ok, end_reason="progress")] * 3 + [dict(bad, end_reason="max_steps")] * 4
           + [dict(bad, end_reason="left_map"), dict(ok, end_reason="max_calls")])
    row = M.summarise(eps)["all"]
    p, n = 4 / 9, 9
    assert row["sr_pct"] == pytest.approx(100 * p)
    assert row["sr_se_pct"] == pytest.approx(100 * math.sqrt(p * (1 - p) / n))
    assert row["osr_se_pct"] == 0.0 and row["ne_se_m"] == pytest.approx(np.std([5.0] * 4 + [95.0] * 5) / 3)
    assert row["end_reasons"] == {"stop": 3, "step_limit": 5, "left_map": 1, "off_map_at_end": 0,
                                  "successes_by_stop": 3}
    assert M.summarise(eps, lambda rs: {"k": len(rs)})["all"]["k"] == 9  # diagnostics join every row
    assert M.summarise([])["all"]["n"] == 0
