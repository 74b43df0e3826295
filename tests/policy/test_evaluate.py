"""Batched evaluation: per-difficulty JSON, the same decisions as a one-episode Policy replay, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from hett_uav.citynav.metrics import episode_metrics, summarise
from hett_uav.citynav.tasks import TaskError, select
from hett_uav.cli import main
from hett_uav.policy.checkpoint import save_checkpoint
from hett_uav.policy.evaluate import (
    EvalError,
    HettAgent,
    agent_diagnostics,
    better_validation,
    evaluate,
    interleave_shards,
    load_report,
    rank_share,
    run_episodes,
    truncate_at_threshold,
    tune_stop_threshold,
    write_report,
)
from hett_uav.policy.model import HettModel
from hett_uav.policy.policy import Policy, PolicyBatch, PolicyConfig
from hett_uav.policy.text import Vocabulary

from .fake_city import INSTRUCTIONS, make_bench, tiny_config


@pytest.fixture(scope="module")
def bench():
    return make_bench(n_train=4, n_val=6)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(3)
    return HettModel(tiny_config(), Vocabulary.build(INSTRUCTIONS)).eval()


def test_report_has_per_difficulty_rows_and_every_episode(bench, net, tmp_path):
    tasks = bench.tasks("val_unseen")
    rep = evaluate(HettAgent(PolicyBatch(net, PolicyConfig(max_steps=5))), bench, tasks, "val_unseen", batch_size=4)
    assert set(rep["summary"]) == {"all", "easy", "medium", "hard"}
    assert rep["summary"]["all"]["n"] == 6 and sum(rep["summary"][d]["n"] for d in ("easy", "medium", "hard")) == 6
    for row in rep["summary"].values():
        assert {"n", "ne_m", "sr_pct", "osr_pct", "spl_pct", "goal_err_m"} <= set(row)
    ep = rep["episodes"][0]
    assert len(ep["predictions"]) == len(ep["decision_at"]) >= 1
    assert {"stage", "goal_xy_map", "progress", "turn_rad"} <= set(ep["predictions"][0])
    steps = np.diff(np.asarray(ep["trajectory"])[:, :2], axis=0)
    assert np.all(np.hypot(steps[:, 0], steps[:, 1]) <= 5.0 + 2e-3)  # logged every 5 m at most (3-decimal JSON)
    path = tmp_path / "e.json"
    write_report(path, rep)
    back = load_report(path)
    assert back["summary"]["all"]["sr_pct"] == pytest.approx(rep["summary"]["all"]["sr_pct"])
    assert [e["episode_id"] for e in back["episodes"]] == [t.episode_id for t in tasks]


def test_evaluation_decisions_equal_a_policy_replay(bench, net):
    """The batched evaluator and the onboard-style Policy loop take the same decisions for an episode."""
    tasks = bench.tasks("val_unseen")
    rep = evaluate(HettAgent(PolicyBatch(net, PolicyConfig(max_steps=6, stop_threshold=0.97))), bench, tasks,
                   "val_unseen", batch_size=3)
    for k in (0, 4):
        task, ep = tasks[k], rep["episodes"][k]
        policy = Policy(net, PolicyConfig(max_steps=6, stop_threshold=0.97))
        policy.reset(task.instruction, task.landmarks, frame=task.frame)
        pose = task.start
        replay = []
        for _ in range(10):
            d = policy.step(bench.renderer(task.map_name).render(*pose), pose)
            replay.append(d)
            if d.stop:
                break
            pose = (d.target_xy_map[0], d.target_xy_map[1], d.target_z, d.target_yaw_rad)
        assert replay and [d.stage for d in replay] == [p["stage"] for p in ep["predictions"]]
        for d, p in zip(replay, ep["predictions"], strict=True):
            assert d.goal_xy_map == pytest.approx(p["goal_xy_map"], abs=2e-3)
            assert d.progress == pytest.approx(p["progress"], abs=1e-4)
        assert ep["trajectory"][-1][:2] == pytest.approx(list(pose[:2]), abs=2e-3)


def test_forked_workers_fly_the_same_batches_as_one_process(bench, net):
    """run_episodes(workers=2): the same results, in task order, as one process on one thread (the batches
    are the same whoever flies them), even after the parent ran a team of threads (GNU OpenMP hangs a
    forked team); a worker that dies is an error, not a hang; the ranks' share of torchrun evaluation is
    whole batches, put back in order."""
    tasks = bench.tasks("val_unseen")
    agent = HettAgent(PolicyBatch(net, PolicyConfig(max_steps=5)))
    threads = torch.get_num_threads()
    run_episodes(agent, bench, tasks, batch_size=2)  # the parent has run a team of threads before it forks
    two = run_episodes(agent, bench, tasks, batch_size=2, workers=2)
    assert [e["episode_id"] for e in two] == [t.episode_id for t in tasks]
    assert torch.get_num_threads() == threads
    with pytest.raises(EvalError, match="workers must be >= 1"):
        run_episodes(agent, bench, tasks, workers=0)
    torch.set_num_threads(1)  # one process on one thread: what each worker is
    try:
        one = run_episodes(agent, bench, tasks, batch_size=2)
    finally:
        torch.set_num_threads(threads)
    assert two == one
    assert run_episodes(agent, bench, tasks[:2], batch_size=2, workers=4) == one[:2]  # fewer batches than workers
    for n in range(12):
        for bs in (1, 2, 5):
            for w in (1, 2, 3):
                shards = [rank_share(list(range(n)), bs, r, w) for r in range(w)]
                for r, shard in enumerate(shards):  # rank r holds batches r, r + w, ...
                    assert shard == [i for i in range(n) if (i // bs) % w == r]
                assert interleave_shards(shards, n, bs) == list(range(n))
    with pytest.raises(EvalError, match="gathered 1 evaluation results for 3"):
        interleave_shards([[0], []], 3, 1)


def test_a_worker_that_dies_is_an_error_not_a_hang(bench, net, monkeypatch):
    import os

    from hett_uav.policy import evaluate as ev

    monkeypatch.setattr(ev, "_run_batch", lambda *a: os._exit(7))  # the forked workers inherit it
    agent = HettAgent(PolicyBatch(net, PolicyConfig(max_steps=5)))
    with pytest.raises(RuntimeError, match="an evaluation worker died"):
        run_episodes(agent, bench, bench.tasks("val_unseen"), batch_size=2, workers=2)
    assert ev._FORKED is None


def test_threshold_truncation_equals_a_real_run(bench, net):
    tasks = bench.tasks("val_unseen")
    free = evaluate(HettAgent(PolicyBatch(net, PolicyConfig(max_steps=6, stop_threshold=1.0))), bench, tasks,
                    "val_unseen")["episodes"]
    progress = sorted(p["progress"] for e in free for p in e["predictions"] if "progress" in p and p["stage"] != "stop")
    values = sorted(set(progress))
    k = len(values) // 2
    th = (values[k - 1] + values[k]) / 2  # some episodes stop early, some do not (no ties with th)
    real = evaluate(HettAgent(PolicyBatch(net, PolicyConfig(max_steps=6, stop_threshold=th))), bench, tasks,
                    "val_unseen")["episodes"]
    assert len(free) == len(real) == len(tasks) == 6
    for f, r in zip(free, real, strict=True):
        t = truncate_at_threshold(f, th)
        assert t["trajectory"] == r["trajectory"]
        assert t["ne_m"] == pytest.approx(r["ne_m"])
    best, table = tune_stop_threshold(free, [th, 0.99])
    assert best in table and table[th]["n"] == len(tasks)


def test_an_episode_that_leaves_the_map_is_counted_not_ended(bench):
    """As the released evaluators, `evaluate` flies on off the map; the summary counts such episodes."""
    from hett_uav.citynav.tasks import Step
    from hett_uav.policy.evaluate import run_episodes

    class East:
        name, max_calls, needs_observation = "east", 6, False

        def reset(self, tasks):
            pass

        def act(self, observations, poses):
            return [Step((p[0] + 30.0, p[1], p[2], 0.0), False, {}) for p in poses]

    res = run_episodes(East(), bench, bench.tasks("val_unseen")[:2], batch_size=2)
    x_max = bench.map_bounds(res[0]["map_name"])[2]
    for r in res:
        assert r["end_reason"] == "max_calls" and r["off_map_at_end"] and r["trajectory"][-1][0] > x_max
        assert len(r["predictions"]) == 6
    ends = summarise(res)["all"]["end_reasons"]
    assert ends["step_limit"] == 2 and ends["off_map_at_end"] == 2 and ends["left_map"] == 0


def test_summary_diagnostics_hand_made():
    """Median first-goal error and the fine stage's heading error against the bearing to the target."""
    traj = [(0.0, 0.0, 60.0, 0.0), (10.0, 0.0, 60.0, math.pi / 2)]
    target = (10.0, 10.0)  # from (10, 0) facing north (yaw pi/2) the target is straight ahead
    preds = [{"stage": "coarse", "goal_xy_map": [10.0, 4.0], "turn_rad": 0.0},
             {"stage": "fine", "goal_xy_map": [10.0, 4.0], "turn_rad": math.radians(30.0)},
             {"stage": "fine", "goal_xy_map": [10.0, 4.0], "turn_rad": math.radians(-90.0)}]
    e1 = dict(episode_metrics(traj, target), target_xy=list(target), trajectory=traj, decision_at=[0, 1, 1],
              predictions=preds)
    e2 = dict(e1, predictions=[dict(preds[0], goal_xy_map=[10.0, 30.0])], decision_at=[0])
    row = summarise([e1, e2], agent_diagnostics)["all"]
    assert row["goal_err_m"] == pytest.approx((6.0 + 20.0) / 2)  # median of two
    assert row["fine_heading_err_deg"] == pytest.approx((30.0 + 90.0) / 2)
    no_goals = [dict(e1, predictions=[{"stage": "move"}])]
    assert "goal_err_m" not in summarise(no_goals, agent_diagnostics)["all"]


def test_model_selection_prefers_sr_then_lower_ne():
    assert better_validation(10.0, 90.0, 5.0, 20.0)  # more successes win whatever the NE
    assert better_validation(0.0, 200.0, 0.0, 2500.0)  # all at 0 %: nearer the targets wins
    assert not better_validation(0.0, 2500.0, 0.0, 200.0)
    assert not better_validation(5.0, 20.0, 5.0, 20.0)  # a tie keeps the earlier one
    assert better_validation(0.0, 3000.0, -1.0, math.inf)  # the first iteration always counts


def test_select_is_seeded_and_ordered(bench):
    tasks = bench.tasks("val_unseen")
    a, b = select(tasks, 3, seed=5), select(tasks, 3, seed=5)
    assert [t.episode_id for t in a] == [t.episode_id for t in b]
    assert len(a) == 3 and select(tasks, None) == tasks
    with pytest.raises(TaskError):
        select(tasks, 0)


# -- the CLI ----------------------------------------------------------------------------------------


def test_cli_rejects_a_bad_checkpoint(tmp_path, capsys, net):
    bad = tmp_path / "bad.safetensors"
    save_checkpoint(bad, net)
    bad.write_bytes(bad.read_bytes()[:-10])  # truncated
    for path in (bad, tmp_path / "missing.safetensors"):
        rc = main(["eval", "--split", "val_unseen", "--agent", "hett", "--checkpoint", str(path)])
        err = capsys.readouterr().err
        assert rc == 2 and "error" in err and str(path) in err


def test_cli_rejects_a_bad_split_and_agent(capsys):
    assert main(["eval", "--split", "val_nowhere", "--agent", "oracle"]) == 2
    assert "unknown split 'val_nowhere'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["eval", "--split", "val_unseen", "--agent", "superman"])
    assert e.value.code == 2
    assert "invalid choice: 'superman'" in capsys.readouterr().err
    assert main(["eval", "--split", "val_unseen", "--agent", "mgp"]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
    assert main(["eval", "--split", "val_unseen", "--agent", "oracle", "--checkpoint", "x.safetensors"]) == 2
    assert "takes no checkpoint" in capsys.readouterr().err
    assert main(["eval", "--split", "val_unseen", "--agent", "rule", "--fine-turn", "heatmap"]) == 2
    assert "--fine-turn applies to --agent hett only" in capsys.readouterr().err
    assert main(["eval", "--split", "val_unseen", "--agent", "rule", "--workers", "2", "--threads", "2"]) == 2
    assert "--workers 2 runs one torch thread in each worker" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--split", "val_unseen", "--agent", "rule", "--workers", "0"])
    assert "--workers" in capsys.readouterr().err


def test_cli_eval_refuses_an_unwritable_json_before_evaluating(tmp_path, capsys, monkeypatch):
    from hett_uav.policy import evaluate as evaluate_mod

    def no_evaluation(*a, **kw):
        raise AssertionError("evaluated before the --json path was checked")

    monkeypatch.setattr(evaluate_mod, "evaluate", no_evaluation)
    assert main(["eval", "--split", "val_seen", "--agent", "random", "--json", str(tmp_path)]) == 2
    assert "is a folder, not a file to write" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["eval", "--split", "val_seen", "--agent", "random", "--json", str(tmp_path / "file" / "r.json")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_cli_rejects_a_baseline_checkpoint_of_the_wrong_kind(tmp_path, capsys):
    from hett_uav.policy.baseline_models import BaselineConfig, build_baseline

    p = save_checkpoint(tmp_path / "m.safetensors", build_baseline(BaselineConfig(kind="mgp"), Vocabulary.build(["a"])))
    assert main(["eval", "--split", "val_unseen", "--agent", "cma", "--checkpoint", str(p)]) == 2
    assert "m.safetensors holds a mgp policy, not cma" in capsys.readouterr().err
    assert main(["eval", "--split", "val_unseen", "--agent", "hett", "--checkpoint", str(p)]) == 2
    assert "holds a mgp policy, not hett" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_train_eval_plot_on_a_data_root(tmp_path, capsys):
    """End to end through the CLI on a CityNav root on disk: train a tiny HETT, evaluate it, plot it."""
    import json

    from .fake_city import TINY, write_root

    root = tmp_path / "city"
    write_root(root)
    run = tmp_path / "run"
    model = [a for k, v in TINY.items()
             for a in ("--model", f"{k}={json.dumps(list(v) if isinstance(v, tuple) else v)}")]
    rc = main(["train", "--data", str(root), "--out", str(run), "--iterations", "1", "--episodes-per-iter", "4",
               "--steps-per-iter", "3", "--batch-size", "2", "--val-episodes", "3", "--goal-warmup", "2",
               "--no-progress", "--install", str(tmp_path / "installed"), *model])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "installed.safetensors").exists() and (tmp_path / "installed.json").exists()
    out = tmp_path / "hett.json"
    assert main(["eval", "--data", str(root), "--split", "val_unseen", "--agent", "hett", "--checkpoint",
                 str(run / "best.safetensors"), "--json", str(out), "--no-progress"]) == 0
    rep = load_report(out)
    from hett_uav.citynav.tasks import Benchmark

    assert all(len(t.landmarks) == 1 for t in Benchmark(root).tasks("val_unseen"))  # matched "white hall"
    assert set(rep["summary"]) == {"all", "easy", "medium", "hard"} and rep["summary"]["all"]["n"] == 3
    assert rep["meta"]["policy_config"]["stop_threshold"] == pytest.approx(
        json.loads((run / "best.json").read_text())["policy_config"]["stop_threshold"])
    assert "White Hall" not in rep["episodes"][0]["instruction"]  # the instruction text, not the landmark name
    png = tmp_path / "ep.png"
    assert main(["plot", "--report", str(out), "--index", "1", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["eval", "--data", str(root), "--split", "test_unseen", "--agent", "human", "--original",
                 "--no-progress"]) == 0
    assert "human on test_unseen" in capsys.readouterr().out
    assert main(["train", "--data", str(root), "--model", "history_grid=99"]) == 2
    assert "history_grid" in capsys.readouterr().err
    assert main(["train", "--data", str(root), "--model", "widht=3"]) == 2
    assert "unknown model config fields ['widht']" in capsys.readouterr().err


def test_make_results_builds_the_tables_and_checks(tmp_path):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).parents[2] / "scripts" / "make_results.py"
    spec = importlib.util.spec_from_file_location("make_results", script)
    mr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mr)
    evals = tmp_path / "evals"

    def report(agent, sr):
        row = {"n": 1000, "ne_m": 30.0, "sr_pct": sr, "osr_pct": sr + 5, "spl_pct": sr / 2}
        return {"kind": "hett-eval", "agent": agent, "split": "x", "summary": {"all": row}, "meta": {}, "episodes": []}

    for row, agent, sr_pct in (("hett", "hett", 30.0), ("mgp", "mgp", 10.0), ("seq2seq", "seq2seq", 1.0),
                               ("cma", "cma", 2.0), ("abl_g0", "hett", 35.0)):
        for split in ("val_seen", "val_unseen", "test_unseen"):
            write_report(evals / f"{row}.{split}.json", report(agent, sr_pct))
    out = tmp_path / "results.md"
    assert mr.main(["--evals", str(evals), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| HETT* (shipped default) | 30.0 / 30.00 ± 1.45 / 35.00 / 15.00 (1000)" in text  # SE from SR and n
    assert "- PASS: Val unseen: HETT SR (30.00 ± 1.45) >= 2 x MGP SR (10.00 ± 0.95) beyond 2 SE" in text
    assert "- FAIL: Val seen: HETT without the history grid has lower SR (35.00 ± 1.51 vs 30.00 ± 1.45)" in text
    assert "- FAIL: Test unseen: HETT without the history grid has lower SR (35.00 ± 1.51 vs 30.00 ± 1.45)" in text
    assert "| 0 x 0 | 30.0 / 35.00 ± 1.51 / 40.00 | 30.0 / 35.00 ± 1.51 / 40.00 | 30.0 / 35.00 ± 1.51 / 40.00 |" in text
    assert "- MISSING: Val seen: HETT with a 7 x 7 grid" in text
    assert "- PASS: Val unseen has >= 1,000 episodes (1000)" in text
    assert "- FAIL: Test unseen: shipped HETT SR >= 44 % (30.00 ± 1.45)" in text
    # issue 10's baseline checks: 30 % is 3.0 x MGP's 10 %, but not beyond 2 SE of 2.65 x MGP on 1,000 episodes
    assert ("- FAIL: Test unseen: shipped HETT >= 2.65 x MGP beyond 2 SE (30.00 ± 1.45 vs 2.65 x 10.00 ± 0.95 = "
            "26.50 ± 2.51; ratio 3.00)") in text
    assert "- PASS: Test unseen: shipped HETT above Seq2Seq beyond 2 SE (30.00 ± 1.45 vs 1.00 ± 0.31)" in text
    assert "- PASS: Test unseen: shipped HETT above CMA beyond 2 SE (30.00 ± 1.45 vs 2.00 ± 0.44)" in text
    write_report(evals / "mgp.test_unseen.json", report("mgp", 8.0))
    assert mr.main(["--evals", str(evals), "--out", str(out)]) == 0
    assert "- PASS: Test unseen: shipped HETT >= 2.65 x MGP beyond 2 SE" in out.read_text()
    write_report(evals / "mgp.test_unseen.json", report("mgp", 10.0))
    # 2 SE decide: 31 % vs 30 % on 1,000 episodes each is within noise
    write_report(evals / "abl_g3.val_seen.json", report("hett", 29.0))
    assert mr.main(["--evals", str(evals), "--out", str(out)]) == 0
    assert "- FAIL: Val seen: HETT with a 3 x 3 grid has lower SR (29.00 ± 1.43 vs 30.00 ± 1.45)" in out.read_text()
    assert mr.main(["--evals", str(tmp_path / "none"), "--out", str(out)]) == 2
    # a new shipped default: the ablation rows are judged against the default they were trained beside
    for split in ("val_seen", "val_unseen", "test_unseen"):
        write_report(evals / f"hett_prev.{split}.json", report("hett", 40.0))
    assert mr.main(["--evals", str(evals), "--out", str(out), "--ablation-base", "hett_prev"]) == 0
    text = out.read_text()
    assert "- PASS: Val unseen: HETT without the history grid has lower SR (35.00 ± 1.51 vs 40.00 ± 1.55)" in text
    assert "| 5 x 5 | 30.0 / 40.00 ± 1.55 / 45.00 |" in text
    assert "the default the ablation rows were trained beside (`hett_prev`" in text
    assert "| HETT* (shipped default) | 30.0 / 30.00 ± 1.45 / 35.00 / 15.00 (1000)" in text  # the main table's
    assert "- FAIL: Test unseen: shipped HETT SR >= 44 % (30.00 ± 1.45)" in text
    for split in ("val_seen", "val_unseen", "test_unseen"):
        (evals / f"hett_prev.{split}.json").unlink()
    # MGP on the original annotations alone brings the ablation tables (its row in the annotations table)
    base = tmp_path / "base"
    for row, agent, sr_pct in (("hett", "hett", 30.0), ("mgp", "mgp", 10.0), ("mgp_original", "mgp", 5.0)):
        write_report(base / f"{row}.val_seen.json", report(agent, sr_pct))
    assert mr.main(["--evals", str(base), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| MGP | original | 30.0 / 5.00 ± 0.69 / 10.00 | – / – / – | – / – / – |" in text
    assert "- PASS: Val seen: MGP refined beats original annotations (10.00 ± 0.95 vs 5.00 ± 0.69)" in text
    # the episode count issue 10 asks for is the refined split's: an original-annotation report does not count
    orig = report("mgp", 5.0)
    orig["summary"]["all"]["n"], orig["meta"]["refined"] = 1200, False
    write_report(base / "mgp_original.val_unseen.json", orig)
    write_report(base / "mgp.val_unseen.json", report("mgp", 10.0) | {"meta": {"refined": True}})
    assert mr.main(["--evals", str(base), "--out", str(out)]) == 0
    assert "- PASS: Val unseen has >= 1,000 episodes (1000)" in out.read_text()
    # earlier reports: the section names which of its rows the main table has on the current splits
    earlier = tmp_path / "earlier"
    write_report(earlier / "mgp.val_unseen.json", report("mgp", 9.0))
    write_report(earlier / "abl_s1.val_unseen.json", report("hett", 20.0))
    assert mr.main(["--evals", str(evals), "--out", str(out), "--earlier", str(earlier)]) == 0
    text = out.read_text()
    assert "Evaluated again on the current splits (above): mgp. Not rerun: abl_s1;" in text
    # reports with their episodes: the orderings are judged on the paired difference (same episodes). Full
    # HETT 52 % vs the ablation 48 % on 400 episodes: independent SEs 2.50 + 2.50 -> 2 SE of the difference
    # 7.07 (FAIL); paired, the two differ on 24 episodes (20 vs 4): +4.00 ± 1.21 (PASS)
    paired_dir = tmp_path / "paired"

    def with_episodes(agent, wins):
        eps = []
        for k in range(400):
            traj = [[0.0, 0.0, 50.0, 0.0], [100.0 if k in wins else 50.0, 0.0, 50.0, 0.0]]
            eps.append({"episode_id": f"m/{k}", "difficulty": "easy", "trajectory": traj, "decision_at": [0],
                        "predictions": [], "end_reason": "progress", **episode_metrics(traj, (100.0, 0.0))})
        return {"kind": "hett-eval", "agent": agent, "split": "x", "summary": {}, "meta": {}, "episodes": eps}

    both = set(range(188))
    for split in ("val_seen", "val_unseen", "test_unseen"):
        write_report(paired_dir / f"hett.{split}.json", with_episodes("hett", both | set(range(200, 220))))
        write_report(paired_dir / f"abl_g0.{split}.json", with_episodes("hett", both | set(range(300, 304))))
    assert mr.main(["--evals", str(paired_dir), "--out", str(out)]) == 0
    text = out.read_text()
    assert ("- PASS: Val unseen: HETT without the history grid has lower SR (48.00 ± 2.50 vs 52.00 ± 2.50; "
            "paired difference +4.00 ± 1.21)") in text
    mr_evals = mr.load_evals(paired_dir)
    assert mr.beyond_2se(mr_evals, "hett", "abl_g0", "val_unseen")
    mr_evals[("abl_g0", "val_unseen")]["paired"]["episode_ids_sha256"] = "other episodes"
    assert mr.paired_difference(mr_evals, "hett", "abl_g0", "val_unseen") is None
    assert not mr.beyond_2se(mr_evals, "hett", "abl_g0", "val_unseen")  # independent: 4.00 < 7.07
    slim_p = tmp_path / "slim_paired"
    assert mr.main(["--evals", str(paired_dir), "--out", str(out), "--summaries-to", str(slim_p)]) == 0
    assert mr.main(["--evals", str(slim_p), "--out", str(out)]) == 0  # the slim copies keep the pairing
    assert "paired difference +4.00 ± 1.21)" in out.read_text()
    slim = tmp_path / "slim"
    assert mr.main(["--evals", str(evals), "--out", str(out), "--summaries-to", str(slim)]) == 0
    kept = json.loads((slim / "hett.val_unseen.json").read_text())
    assert "episodes" not in kept and kept["episodes_stripped"] == 0 and kept["summary"]["all"]["sr_pct"] == 30.0
    assert f"reports in `{slim}`" in out.read_text()
    # the view path probe: its rounds, and the rule's errors on the same walks from a --rule-only run
    row = {"steps": 100, "seconds": 5.0}
    for s, v in (("train", 30.0), ("val_seen", 40.0), ("val_unseen", 44.0), ("test_unseen", 47.0)):
        row.update({f"{s}_deg": v, f"{s}_far_deg": v - 2})
    probe, rule = tmp_path / "probe.json", tmp_path / "rule.json"
    probe.write_text(json.dumps({"args": {"walks": 10, "cue": True}, "rounds": [row]}))
    rule.write_text(json.dumps({"rule": {"val_seen_deg": 52.3, "val_seen_far_deg": 51.5, "val_unseen_deg": 48.1,
                                         "val_unseen_far_deg": 45.3, "test_unseen_deg": 46.0,
                                         "test_unseen_far_deg": 45.7}}))
    assert mr.main(["--evals", str(evals), "--out", str(out), "--probe", str(probe), "--probe-rule", str(rule)]) == 0
    text = out.read_text()
    assert "| rule, same walks (no training) | – | 52.3 (51.5) | 48.1 (45.3) | 46.0 (45.7) | – |" in text
    assert "- PASS: View path probe, val_unseen walks: below the rule's error on the same walks (44.0 vs 48.1" in text
    assert "- FAIL: View path probe, test_unseen walks: below the rule's error on the same walks (47.0 vs 46.0" in text
    assert "walks=10, cue=True" in text
    # a `train-viewpath --eval` report: one round of a checkpoint whose steps are not recorded
    probe.write_text(json.dumps({"args": {"walks": 10, "checkpoint": "ck.safetensors"},
                                 "rounds": [row | {"steps": None}]}))
    assert mr.main(["--evals", str(evals), "--out", str(out), "--probe", str(probe)]) == 0
    text = out.read_text()
    assert "`hett-uav train-viewpath --eval ck.safetensors --rule --heldout" in text
    assert "the trained view path in `ck.safetensors`" in text
    assert "| ? | 30.0 (28.0) | 40.0 (38.0) | 44.0 (42.0) | 47.0 (45.0) | 5 |" in text


def test_one_se_rule_takes_the_best_spl_among_srs_the_split_cannot_tell_apart():
    from hett_uav.policy.evaluate import EvalError, one_se_stop_threshold

    def row(sr, se, spl):
        return {"sr_pct": sr, "sr_se_pct": se, "spl_pct": spl}

    table = {0.8: row(40.0, 1.5, 38.0), 0.88: row(52.7, 1.5, 44.2), 0.9: row(53.3, 1.5, 41.7),
             0.92: row(53.5, 1.5, 39.7), 0.98: row(53.5, 1.5, 39.7)}
    assert one_se_stop_threshold(table) == 0.88  # 52.7 >= 53.5 - 1.5; 0.8 is too far below
    assert one_se_stop_threshold({**table, 0.88: row(51.9, 1.5, 44.2)}) == 0.9  # now beyond one SE
    tie = {0.92: row(53.5, 1.5, 39.7), 0.98: row(53.5, 1.5, 39.7)}
    assert one_se_stop_threshold(tie) == 0.98  # a tie keeps the threshold that stops later
    with pytest.raises(EvalError):
        one_se_stop_threshold({})


def test_a_minimum_stop_share_keeps_only_thresholds_whose_stop_ends_most_successes():
    """The table tune-stop printed for a view path trained on 36 maps (val unseen, 1,099 episodes): by the
    one-SE rule alone 0.80, whose stop ends 251 of 651 successes; with the stop asked to end most, 0.78."""
    from hett_uav.policy.evaluate import EvalError, one_se_stop_threshold, stop_share

    def row(sr, se, spl, by_stop):
        return {"sr_pct": sr, "sr_se_pct": se, "spl_pct": spl, "n": 1099,
                "end_reasons": {"successes_by_stop": by_stop}}

    table = {0.76: row(53.78, 1.50, 46.89, 519), 0.78: row(57.32, 1.49, 48.02, 458),
             0.80: row(59.24, 1.48, 46.18, 251), 0.82: row(59.51, 1.48, 44.04, 28), 0.84: row(59.51, 1.48, 43.79, 0)}
    assert one_se_stop_threshold(table) == 0.80
    assert one_se_stop_threshold(table, 0.5) == 0.78
    assert stop_share(table[0.78]) == pytest.approx(458 / 630) and stop_share(table[0.80]) < 0.5
    never = {th: r for th, r in table.items() if th >= 0.80}  # no threshold's stop ends most: all take part
    assert one_se_stop_threshold(never, 0.5) == one_se_stop_threshold(never) == 0.80
    assert stop_share(row(0.0, 0.0, 0.0, 0)) == 0.0
    with pytest.raises(EvalError, match="min_stop_share"):
        one_se_stop_threshold(table, 1.0)
    with pytest.raises(EvalError, match="max_cost_se"):
        one_se_stop_threshold(table, 0.5, max_cost_se=-1.0)


def test_a_stop_that_costs_more_than_two_se_of_success_is_not_forced():
    """The table tune-stop printed for a no-history ablation of seed 2 (val unseen, 1,099 episodes): its
    progress head never leaves 0.62-0.68, so the only thresholds whose stop ends most successes fire far
    from the goal (21 % against 56 % never stopping). The stop share is not bought at that price: the choice
    falls back to every threshold. A stop that costs less than 2 SE (the shipped default's 0.78, 2.2 points
    below 59.5 +- 1.5) still counts."""
    from hett_uav.policy.evaluate import one_se_stop_threshold, stop_share

    def row(sr, se, spl, by_stop):
        return {"sr_pct": sr, "sr_se_pct": se, "spl_pct": spl, "n": 1099,
                "end_reasons": {"successes_by_stop": by_stop}}

    collapsed = {0.62: row(0.91, 0.29, 0.9, 10), 0.64: row(4.55, 0.63, 4.4, 49), 0.66: row(21.47, 1.24, 20.6, 228),
                 0.68: row(56.32, 1.50, 41.0, 0), 0.98: row(56.32, 1.50, 41.0, 0)}
    assert stop_share(collapsed[0.66]) > 0.5
    assert one_se_stop_threshold(collapsed, 0.5) == 0.98
    assert one_se_stop_threshold(collapsed, 0.5, max_cost_se=30.0) == 0.66  # no cap: the old choice
    shipped = {0.78: row(57.32, 1.49, 48.02, 458), 0.80: row(59.24, 1.48, 46.18, 251),
               0.82: row(59.51, 1.48, 44.04, 28)}
    assert one_se_stop_threshold(shipped, 0.5) == 0.78
    assert one_se_stop_threshold(shipped, 0.5, max_cost_se=1.0) == 0.80  # 2.2 points is more than 1 SE


def test_cli_tune_stop_refuses_to_rewrite_the_shipped_checkpoint_in_place(capsys):
    from hett_uav.policy.cli_eval import DEFAULT_CHECKPOINT

    before = DEFAULT_CHECKPOINT.read_bytes()
    assert main(["tune-stop", "--checkpoint", str(DEFAULT_CHECKPOINT), "--episodes", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "is the shipped checkpoint" in err and "give --out P" in err
    assert DEFAULT_CHECKPOINT.read_bytes() == before


def test_cli_tune_stop_rewrites_the_threshold_and_keeps_the_weights(tmp_path, capsys, net):
    """tune-stop on a data root: the chosen threshold is the rule's over the very table it printed, the
    saved pair loads with it, the network is unchanged, and a bad --out is refused before any work."""
    from hett_uav.policy.checkpoint import load_checkpoint
    from hett_uav.policy.evaluate import DEFAULT_THRESHOLDS, one_se_stop_threshold

    from .fake_city import write_root

    root = tmp_path / "city"
    write_root(root)
    src = save_checkpoint(tmp_path / "h.safetensors", net, PolicyConfig(max_steps=6, stop_threshold=0.5))
    before = (tmp_path / "h.safetensors").read_bytes()
    assert main(["tune-stop", "--checkpoint", str(src), "--data", str(root), "--out", str(tmp_path / "x.pt")]) == 2
    assert "must end in .safetensors" in capsys.readouterr().err
    assert (tmp_path / "h.safetensors").read_bytes() == before
    # a --json that cannot be written is refused before the evaluation and before the checkpoint is rewritten
    assert main(["tune-stop", "--checkpoint", str(src), "--data", str(root), "--json", str(tmp_path)]) == 2
    assert "is a folder, not a file to write" in capsys.readouterr().err
    assert (tmp_path / "h.safetensors").read_bytes() == before
    out, installed, rep = tmp_path / "t.safetensors", tmp_path / "i.safetensors", tmp_path / "r.json"
    assert main(["tune-stop", "--checkpoint", str(src), "--data", str(root), "--out", str(out), "--install",
                 str(installed), "--json", str(rep), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    report = load_report(rep)
    assert report["meta"]["policy_config"]["stop_threshold"] == 1.0
    _, table = tune_stop_threshold(report["episodes"], DEFAULT_THRESHOLDS)
    chosen = one_se_stop_threshold(table, 0.5)  # the default --min-stop-share
    tuned = load_checkpoint(out)
    assert tuned.policy_config.stop_threshold == chosen and tuned.policy_config.max_steps == 6
    assert tuned.meta["stop_tuning"]["previous_stop_threshold"] == 0.5
    assert tuned.meta["stop_tuning"]["min_stop_share"] == 0.5
    assert tuned.meta["stop_tuning"]["episodes"] == report["summary"]["all"]["n"]
    assert f"* {chosen:.2f}" in printed and f"-> {chosen:.2f}" in printed
    for k, v in net.state_dict().items():
        assert torch.equal(tuned.model.state_dict()[k], v)
    assert load_checkpoint(installed).policy_config.stop_threshold == chosen
    assert (tmp_path / "h.safetensors").read_bytes() == before  # --out given: the source is left alone


def _group_members(pgid: int) -> list[int]:
    """Live processes of process group `pgid` (from /proc)."""
    import os

    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", encoding="ascii", errors="replace") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":  # state, ppid, pgrp
            out.append(int(d))
    return out


@pytest.mark.skipif(not __import__("os").path.isdir("/proc"), reason="needs /proc to find the workers")
def test_ctrl_c_ends_eval_workers_and_leaves_no_process(tmp_path):
    """Ctrl-C at a terminal (SIGINT to the whole process group) during `eval --workers 2`: exit 130,
    'interrupted', no report half-written, and every worker gone."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from hett_uav.errors import EXIT_INTERRUPTED

    report = tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "hett_uav.cli", "eval", "--split", "val_unseen", "--agent",
                             "rule", "--workers", "2", "--batch-size", "2", "--no-progress", "--json", str(report)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while len(_group_members(proc.pid)) < 3:  # the command and its two workers
            assert proc.poll() is None and time.monotonic() < deadline, "the workers never started"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == EXIT_INTERRUPTED
        assert "interrupted" in proc.stderr.read().decode()
        assert not report.exists()
        deadline = time.monotonic() + 10
        while _group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _group_members(proc.pid) == []
    finally:
        if proc.poll() is None or _group_members(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
