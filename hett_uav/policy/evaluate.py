"""Batched evaluation of an agent on a CityNav split: every episode's trajectory, predictions and metrics.

    bench = Benchmark(root, refined=True)
    tasks = bench.tasks("val_unseen")
    report = evaluate(HettAgent(policy_batch), bench, tasks, split="val_unseen")
    write_report("eval.json", report)

An agent is a `citynav.tasks.NavAgent` (`reset(tasks)`, `act(observations, poses) -> list[Step]`): it
is flown by `citynav.env.fly_batch` over a batch of episodes in lock step, one call per macro-step for
the whole batch (so the network of a learned agent runs once per step for all of them), each episode a
`citynav.env.Flight`, the same flight logic `CityNavEnv` steps. As in the released evaluators, an episode
ends when the agent stops or has had its `max_calls`; leaving the map does not end it. The HETT rows are driven by
`hett_uav.policy.policy.PolicyBatch`, the same object `Policy` (the onboard agent's) wraps, so the
decisions are the ones the vehicle would take.

Protocol (citynav-format.md): agents start at the episode's start pose at ground + 50 m; the metrics are
2-D with a 20 m threshold (NE, SR, OSR over the logged poses, SPL with l* the straight start-target
distance), per split and per difficulty where the difficulty files exist; the report's summary is
`citynav.metrics.summarise` of the episode records with `agent_diagnostics` added to each row.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hett_uav.citynav.env import fly_batch
from hett_uav.citynav.geo import wrap_pi
from hett_uav.citynav.metrics import episode_metrics, summarise
from hett_uav.citynav.tasks import Benchmark, NavAgent, Step, Task
from hett_uav.errors import HettError
from hett_uav.io import write_json

REPORT_KIND = "hett-eval"
REPORT_VERSION = 1


class EvalError(HettError):
    """An evaluation request that cannot be run (bad split, agent, episode selection)."""


# ---------------------------------------------------------------------------------------------------
# agents


class HettAgent:
    """The HETT rows: a `PolicyBatch` (the object behind the onboard `Policy`) as an evaluation agent."""

    name = "hett"
    needs_observation = True

    def __init__(self, policy_batch):
        self.policy = policy_batch
        self.max_calls = policy_batch.config.max_steps + 1

    def reset(self, tasks: Sequence[Task]) -> None:
        self.policy.reset([t.instruction for t in tasks], [t.landmarks for t in tasks], [t.frame for t in tasks])

    def act(self, observations, poses) -> list[Step]:
        out = []
        for d in self.policy.step(observations, poses):
            info = {"stage": d.stage, "goal_xy_map": [round(v, 3) for v in d.goal_xy_map],
                    "progress": round(d.progress, 5), "turn_rad": round(d.turn_rad, 5)}
            if d.goal_source != "model":
                info["goal_source"] = d.goal_source
            if d.stop:
                info["reason"] = d.reason
            out.append(Step((d.target_xy_map[0], d.target_xy_map[1], d.target_z, d.target_yaw_rad), d.stop, info))
        return out


# ---------------------------------------------------------------------------------------------------
# metrics: the benchmark's (`citynav.metrics.summarise`), plus what an agent's own records allow


def better_validation(sr_pct: float, ne_m: float, best_sr_pct: float, best_ne_m: float) -> bool:
    """Model selection: the higher validation SR; at equal SR the lower NE (so a run whose iterations all
    score 0 % keeps the one that ends nearest its targets, not merely the first)."""
    return (sr_pct, -ne_m) > (best_sr_pct, -best_ne_m)


def agent_diagnostics(episodes: Sequence[dict]) -> dict[str, float]:
    """What a goal-predicting agent's records allow (absent keys where they do not): `goal_err_m`, the median
    distance from the first predicted goal to the target, and `fine_heading_err_deg`, the mean angle between
    the fine stage's commanded heading and the bearing to the target (90 = no better than chance)."""
    goal_err, heading_err = [], []
    for e in episodes:
        preds = e.get("predictions") or []
        if not preds or "target_xy" not in e:
            continue
        tx, ty = e["target_xy"]
        if preds and "goal_xy_map" in preds[0]:
            gx, gy = preds[0]["goal_xy_map"]
            goal_err.append(math.hypot(gx - tx, gy - ty))
        for p, k in zip(preds, e.get("decision_at") or [], strict=False):  # a report from before decision_at has none
            if p.get("stage") == "fine" and "turn_rad" in p:
                x, y, _, yaw = e["trajectory"][k][:4]
                heading_err.append(abs(wrap_pi(yaw + p["turn_rad"] - math.atan2(ty - y, tx - x))))
    out = {}
    if goal_err:
        out["goal_err_m"] = float(np.median(goal_err))
    if heading_err:
        out["fine_heading_err_deg"] = math.degrees(float(np.mean(heading_err)))
    return out


# ---------------------------------------------------------------------------------------------------
# the evaluation loop


def run_episodes(agent: NavAgent, bench: Benchmark, tasks: Sequence[Task], batch_size: int = 16,
                 progress: bool = False, desc: str = "eval", workers: int = 1) -> list[dict]:
    """Drive `agent` over `tasks` in batches; one result dict per task, in task order.

    The batches are tasks[0:batch_size], tasks[batch_size:2 * batch_size], ... whatever `workers` is: with
    workers > 1 that many forked processes of one torch thread each fly them (each takes the next batch when
    it is done; what the parent loaded, renderers included, is shared), so the results are those of one
    process on one thread (a batch's results depend on which episodes share it and on the thread count, not
    on who flies it)."""
    if batch_size < 1:
        raise EvalError(f"batch size must be positive, got {batch_size}")
    if workers < 1:
        raise EvalError(f"workers must be >= 1, got {workers}")
    tasks = list(tasks)
    chunks = batches_of(tasks, batch_size)
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=desc, unit="ep", leave=False)
    flown = (_forked_batches(agent, bench, chunks, min(workers, len(chunks))) if workers > 1 and chunks
             else (_run_batch(agent, bench, chunk) for chunk in chunks))
    for res in flown:
        results.extend(res)
        if bar is not None:
            bar.update(len(res))
    if bar is not None:
        bar.close()
    return results


_FORKED: tuple | None = None  # (agent, bench, chunks) while forked workers fly them


def _forked_batches(agent: NavAgent, bench: Benchmark, chunks: list[list[Task]], workers: int):
    """Each chunk's results, in chunk order, flown by `workers` forked processes of one torch thread each
    (GNU OpenMP cannot run a team of threads in a process forked from one that has had one: it hangs)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    global _FORKED
    if _FORKED is not None:
        raise EvalError("run_episodes with workers > 1 cannot nest")
    for name in sorted({t.map_name for chunk in chunks for t in chunk}):
        bench.renderer(name)  # built once here, shared by the workers
    _FORKED = (agent, bench, chunks)
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_init_worker)
    finished = False
    try:
        yield from pool.map(_fly_chunk, range(len(chunks)))
        finished = True
    except BrokenProcessPool as e:
        raise RuntimeError(f"an evaluation worker died (killed, out of memory?): {e}") from e
    finally:
        _FORKED = None
        # an error or Ctrl-C: the batches in flight are not waited for (no public way to end them before 3.14)
        procs = [] if finished else list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=finished, cancel_futures=True)
        for proc in procs:
            proc.kill()
            proc.join()


def _init_worker() -> None:
    import signal

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it ends the workers
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    torch.set_num_threads(1)


def _fly_chunk(k: int) -> list[dict]:
    agent, bench, chunks = _FORKED  # type: ignore[misc]
    return _run_batch(agent, bench, chunks[k])


def _run_batch(agent: NavAgent, bench: Benchmark, tasks: list[Task]) -> list[dict]:
    out = []
    for t, f in zip(tasks, fly_batch(agent, bench, tasks), strict=True):
        m = episode_metrics(f.trajectory, t.target_xy)
        x0, y0, x1, y1 = bench.map_bounds(t.map_name)
        m["off_map_at_end"] = not (x0 <= f.pose[0] <= x1 and y0 <= f.pose[1] <= y1)
        out.append({
            "episode_id": t.episode_id, "map_name": t.map_name, "difficulty": t.difficulty,
            "instruction": t.instruction, "target_xy": list(t.target_xy),
            "trajectory": [[round(v, 3) for v in p] for p in f.trajectory], "decision_at": f.decision_at,
            "predictions": f.decisions, "end_reason": f.end_reason, **m,
        })
    return out


def evaluate(agent: NavAgent, bench: Benchmark, tasks: Sequence[Task], split: str, batch_size: int = 16,
             progress: bool = False, meta: dict | None = None, rank: int = 0, world_size: int = 1,
             workers: int = 1) -> dict:
    """Evaluate `agent` on `tasks` (`run_episodes`: `workers` processes); with world_size > 1 rank r flies
    batches r, r + world_size, ... (the same batches as one process) and the results are gathered
    (torch.distributed must be initialised). Returns the JSON report."""
    tasks = list(tasks)
    t0 = time.perf_counter()
    mine = rank_share(tasks, batch_size, rank, world_size)
    results = run_episodes(agent, bench, mine, batch_size, progress, desc=f"eval {split}", workers=workers)
    if world_size > 1:
        results = gather_results(results, len(tasks), batch_size, world_size)
    seconds = time.perf_counter() - t0
    return {
        "kind": REPORT_KIND, "version": REPORT_VERSION, "agent": agent.name, "split": split,
        "summary": summarise(results, agent_diagnostics), "seconds": seconds,
        "episodes_per_s": len(tasks) / seconds if seconds > 0 else float("inf"),
        "meta": dict(meta or {}), "episodes": results,
    }


def batches_of(items: Sequence, batch_size: int) -> list[list]:
    """items[0:batch_size], items[batch_size:2 * batch_size], ...: the batches `run_episodes` flies, whoever
    flies them (its workers, torchrun's ranks)."""
    items = list(items)
    return [items[lo: lo + batch_size] for lo in range(0, len(items), batch_size)]


def rank_share(tasks: Sequence[Task], batch_size: int, rank: int, world_size: int) -> list:
    """The tasks of rank `rank`'s batches: batches rank, rank + world_size, ... of `batches_of`."""
    return [t for batch in batches_of(tasks, batch_size)[rank::world_size] for t in batch]


def gather_results(results: list[dict], n_total: int, batch_size: int, world_size: int) -> list[dict]:
    """All ranks' `rank_share` results back in task order, on every rank."""
    import torch.distributed as dist

    shards: list[Any] = [None] * world_size
    dist.all_gather_object(shards, results)
    return interleave_shards(shards, n_total, batch_size)


def interleave_shards(shards: Sequence[Sequence], n_total: int, batch_size: int) -> list:
    """Rank shards (each its `rank_share` of n_total items) back in the original order."""
    out, pos = [], [0] * len(shards)
    for k, batch in enumerate(batches_of(range(n_total), batch_size)):
        r, n = k % len(shards), len(batch)
        out.extend(shards[r][pos[r]: pos[r] + n])
        pos[r] += n
    if len(out) != n_total or any(p != len(s) for p, s in zip(pos, shards, strict=True)):
        raise EvalError(f"gathered {sum(map(len, shards))} evaluation results for {n_total} episodes")
    return out


# ---------------------------------------------------------------------------------------------------
# stop-threshold tuning from one run that never stops on progress


def truncate_at_threshold(result: dict, threshold: float) -> dict:
    """The result the same episode would have had with `threshold`: it stops at the first decision whose
    progress exceeds it. Exact because decisions before the stop do not depend on the threshold; needs
    a run with stop_threshold = 1 (no progress stops) and per-step "progress" predictions."""
    traj, preds = result["trajectory"], result["predictions"]
    stop_at = None
    for k, p in enumerate(preds):
        if p.get("stage") == "stop":
            break
        if p["progress"] > threshold:
            stop_at = k
            break
    if stop_at is None:
        return result
    new_traj = traj[: result["decision_at"][stop_at] + 1]
    p = dict(preds[stop_at], stage="stop", reason="progress")
    out = dict(result, trajectory=new_traj, predictions=preds[:stop_at] + [p], end_reason="progress")
    out.update(episode_metrics(new_traj, result["target_xy"]))
    return out


def tune_stop_threshold(results: Sequence[dict], thresholds: Sequence[float]) -> tuple[float, dict[float, dict]]:
    """The threshold with the best SR (ties: lower NE, then the higher threshold), and every row."""
    table = {}
    for th in thresholds:
        table[float(th)] = summarise([truncate_at_threshold(r, th) for r in results], agent_diagnostics)["all"]
    best = max(table, key=lambda th: (table[th]["sr_pct"], -table[th]["ne_m"], th))
    return best, table


DEFAULT_THRESHOLDS = tuple(round(x, 2) for x in np.arange(0.5, 1.0, 0.02))


def successes(row: dict) -> int:
    """How many episodes of a summary row succeeded (from its SR and episode count)."""
    return round(row["sr_pct"] * row["n"] / 100)


#: how far (standard errors of SR) below the best threshold's SR a threshold may be and still count as the
#: stop that ends most successes (`one_se_stop_threshold`)
STOP_MAX_COST_SE = 2.0


def stop_share(row: dict) -> float:
    """The fraction of a summary row's successes that ended by the agent's stop (0 without successes)."""
    succ = successes(row)
    return row["end_reasons"]["successes_by_stop"] / succ if succ else 0.0


def one_se_stop_threshold(table: dict[float, dict], min_stop_share: float = 0.0,
                          max_cost_se: float = STOP_MAX_COST_SE) -> float:
    """The one-standard-error rule over a `tune_stop_threshold` table: among the thresholds whose SR is
    within one standard error of the best SR, the one with the highest SPL (ties: higher SR, then the
    higher threshold). SR alone cannot tell a stop at the goal from hovering there until the step limit,
    so its best is often a threshold that never fires; within the SR the split cannot tell apart, SPL
    prefers the flights that end at the goal instead of wandering on. With `min_stop_share` only the
    thresholds whose stop ends more than that fraction of their successes take part (0.5: a stop that ends
    most of them), and of those only the ones whose SR is within `max_cost_se` standard errors of the best
    threshold's: a progress head whose every firing threshold fires far from the goal (measured: 21 % SR
    where never stopping scored 56 %) must not be made to stop. Where none is left, every threshold takes
    part (`stop_share` of the choice tells)."""
    if not table:
        raise EvalError("no stop thresholds to choose from")
    if not 0.0 <= min_stop_share < 1.0:
        raise EvalError(f"min_stop_share must be in [0, 1), got {min_stop_share}")
    if not max_cost_se >= 0.0:
        raise EvalError(f"max_cost_se must be >= 0, got {max_cost_se}")
    best_all = max(table.values(), key=lambda row: row["sr_pct"])
    cost_floor = best_all["sr_pct"] - max_cost_se * best_all.get("sr_se_pct", 0.0)
    eligible = ({th: row for th, row in table.items()
                 if stop_share(row) > min_stop_share and row["sr_pct"] >= cost_floor} if min_stop_share else {})
    table = eligible or table
    best_sr = max(table.values(), key=lambda row: row["sr_pct"])
    floor = best_sr["sr_pct"] - best_sr.get("sr_se_pct", 0.0)
    near = [th for th, row in table.items() if row["sr_pct"] >= floor]
    return max(near, key=lambda th: (table[th]["spl_pct"], table[th]["sr_pct"], th))


def write_report(path: str | Path, report: dict) -> None:
    write_json(path, report, indent=None)


def load_report(path: str | Path) -> dict:
    """Read an evaluation JSON written by `write_report`; EvalError when it is not one."""
    import json

    path = Path(path)
    try:
        rep = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise EvalError(f"{path}: not a readable evaluation report: {e}") from e
    if not isinstance(rep, dict) or rep.get("kind") != REPORT_KIND:
        raise EvalError(f"{path}: not a hett-uav evaluation report (kind != {REPORT_KIND!r})")
    return rep
