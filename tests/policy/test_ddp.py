"""DDP on CPU: two gloo processes on 127.0.0.1 take training steps (HETT's and a baseline's, through the
shared loop) and shard an evaluation."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from .fake_city import TINY, make_bench

WORLD = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD),
                      LOCAL_RANK=str(rank))
    import numpy as np
    import torch.distributed as dist

    from hett_uav.policy.evaluate import HettAgent, evaluate
    from hett_uav.policy.policy import PolicyBatch, PolicyConfig
    from hett_uav.policy.train import TrainConfig, Trainer, init_distributed

    torch.set_num_threads(1)
    r, w, dev = init_distributed("cpu")
    assert (r, w) == (rank, WORLD) and dist.get_backend() == "gloo"
    try:
        bench = make_bench(n_train=4, n_val=5)
        cfg = TrainConfig(out=os.path.join(out_dir, "run"), iterations=1, episodes_per_iter=4, steps_per_iter=2,
                          batch_size=2, lr=1e-3, model=TINY, val_episodes=5, progress=False, seed=0,
                          goal_aux_batch=2, ema_decay=0.5)
        tr = Trainer(cfg, bench=bench, rank=r, world_size=w, device=dev)
        ids = tr.iteration_tasks(0)
        tr.buffer = tr.teacher_rollouts(ids)
        # gradients: DDP's gradient equals the mean of the ranks' local gradients
        batch = tr.make_batch(tr.buffer[:2])
        params = [p for p in tr.model.parameters() if p.requires_grad]
        tr.model.zero_grad()
        tr.model(*batch).loss.backward()
        local = [p.grad.clone() for p in params]
        for g in local:
            dist.all_reduce(g)
            g /= w
        tr.model.zero_grad()
        tr.ddp(*batch).loss.backward()
        grad_err = max(float((p.grad - g).abs().max()) for p, g in zip(params, local, strict=True))
        tr.train_steps(2, np.random.default_rng([0, r]))  # the aux goal draws differ per rank
        flat = torch.cat([p.detach().flatten() for p in tr.model.parameters()]
                         + [t.flatten() for _, t in sorted(tr.ema.tensors.items())])
        gathered = [torch.zeros_like(flat) for _ in range(w)]
        dist.all_gather(gathered, flat)
        param_diff = float((gathered[0] - gathered[1]).abs().max())
        rep = evaluate(HettAgent(PolicyBatch(tr.model, PolicyConfig(max_steps=4))), bench, bench.tasks("val_unseen"),
                       "val_unseen", rank=r, world_size=w)
        saved = tr.save("last", 0, with_state=True)
        # the same loop trains a baseline: the warm-up's hand-averaged and the steps' DDP gradients
        from hett_uav.policy.baselines import BaselineTrainConfig, BaselineTrainer

        bcfg = BaselineTrainConfig(kind="mgp", out=os.path.join(out_dir, "mgp"), iterations=1, episodes_per_iter=4,
                                   steps_per_iter=2, batch_size=2, goal_warmup_batch=2, progress=False,
                                   val_episodes=2, ema_decay=0.5, model={"d": 16, "text_dim": 8, "text_buckets": 32})
        bt = BaselineTrainer(bcfg, bench=bench, rank=r, world_size=w, device=dev)
        b0 = torch.cat([p.detach().flatten() for p in bt.model.parameters()])
        bt.goal_warmup(2, np.random.default_rng([1, r]))
        bt.buffer = bt.teacher_rollouts(bt.iteration_tasks(0))
        bt.train_steps(2, np.random.default_rng([2, r]))
        bflat = torch.cat([p.detach().flatten() for p in bt.model.parameters()]
                          + [t.flatten() for _, t in sorted(bt.ema.tensors.items())])
        bgathered = [torch.zeros_like(bflat) for _ in range(w)]
        dist.all_gather(bgathered, bflat)
        Path(out_dir, f"rank{r}.json").write_text(json.dumps({
            "ids": ids, "grad_err": grad_err, "param_diff": param_diff, "episodes": rep["episodes"],
            "buffer": len(tr.buffer), "saved": str(saved) if saved else None,
            "baseline_ids": bt.iteration_tasks(0),
            "baseline_param_diff": float((bgathered[0] - bgathered[1]).abs().max()),
            "baseline_moved": float((bflat[: len(b0)] - b0).abs().max())}))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_ranks_agree(tmp_path):
    mp.spawn(_worker, args=(_free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    res = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(WORLD)]
    assert sorted(res[0]["ids"] + res[1]["ids"]) == [0, 1, 2, 3]  # disjoint shards of the draw
    assert not set(res[0]["ids"]) & set(res[1]["ids"])
    for r in res:
        assert r["grad_err"] < 1e-5
        assert r["param_diff"] == 0.0  # same weights (and moving averages) after steps on different data
        assert r["baseline_param_diff"] == 0.0 and r["baseline_moved"] > 0  # the baseline's too (and it trained)
    assert sorted(res[0]["baseline_ids"] + res[1]["baseline_ids"]) == [0, 1, 2, 3]
    assert res[0]["episodes"] == res[1]["episodes"]  # every rank has the gathered results
    assert res[0]["saved"] and res[1]["saved"] is None  # only rank 0 writes

    # the gathered evaluation equals a single-process one with the same weights
    from hett_uav.policy.checkpoint import load_checkpoint
    from hett_uav.policy.evaluate import HettAgent, evaluate
    from hett_uav.policy.policy import PolicyBatch, PolicyConfig

    ck = load_checkpoint(tmp_path / "run" / "last.safetensors")
    assert ck.extra_tensors["buffer/index"].shape[0] == res[0]["buffer"] + res[1]["buffer"]
    bench = make_bench(n_train=4, n_val=5)
    single = evaluate(HettAgent(PolicyBatch(ck.model, PolicyConfig(max_steps=4))), bench, bench.tasks("val_unseen"),
                      "val_unseen")
    assert len(single["episodes"]) == 5
    assert [e["episode_id"] for e in single["episodes"]] == [e["episode_id"] for e in res[0]["episodes"]]
    for a, b in zip(single["episodes"], res[0]["episodes"], strict=True):
        np.testing.assert_allclose(a["trajectory"], b["trajectory"], atol=0.05)  # thread-count float drift
