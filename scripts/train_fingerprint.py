"""A fingerprint of training: tiny HETT and baseline runs on the test city, printed as JSON.

    PYTHONPATH=CHECKOUT python scripts/train_fingerprint.py OUT.json   # the code (and test city) of CHECKOUT

Run it in two checkouts with the same seed and compare the JSONs to see whether a change to the training
code changed what training does; against a reference commit REF:

    mkdir -p /tmp/ref && git archive REF | tar -x -C /tmp/ref
    PYTHONPATH=/tmp/ref nice -n 15 python scripts/train_fingerprint.py /tmp/ref.json
    PYTHONPATH=$PWD nice -n 15 python scripts/train_fingerprint.py /tmp/new.json
    cmp /tmp/ref.json /tmp/new.json   # identical: training did the same, bit for bit

It runs on one torch thread. HETT: the losses, validation rows and weights digest of a 2-iteration run
(goal warm-up, goal aux, EMA) and of the same run resumed after iteration 0. Baselines (MGP, Seq2Seq,
CMA): the initial weights digest, the cached teacher inputs, the loss on a fixed batch (MGP's state picks
drawn by Python's `random`, seeded, as before the shared loop) and a 2-iteration run's losses. It reads
trees from before the shared DAgger loop too (`teacher_seq` / `_loss`), which is how the loop was checked.
"""
import argparse
import hashlib
import json
import random
import sys
import tempfile
from pathlib import Path

_parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
_parser.add_argument("out", help="the JSON file to write (it is printed too)")
OUT = Path(_parser.parse_args().out)

import numpy as np  # noqa: E402
import torch  # noqa: E402

import hett_uav  # noqa: E402

torch.set_num_threads(1)
sys.path.insert(0, str(Path(hett_uav.__file__).resolve().parent.parent / "tests" / "policy"))  # that tree's city
from fake_city import TINY, make_bench  # noqa: E402

from hett_uav.policy import baselines as B  # noqa: E402
from hett_uav.policy.train import TrainConfig, Trainer  # noqa: E402


def digest(sd):
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


out = {}
with tempfile.TemporaryDirectory() as tmp:
    cfg = dict(out=f"{tmp}/hett", iterations=2, episodes_per_iter=4, steps_per_iter=6, batch_size=4, lr=2e-3,
               model=TINY, val_episodes=3, progress=False, seed=1, goal_warmup_steps=5, goal_warmup_batch=4,
               goal_aux_batch=2, ema_decay=0.9, policy={"max_steps": 6})
    tr = Trainer(TrainConfig(**cfg), bench=make_bench())
    res = tr.fit(log=None)
    out["hett"] = {"history": [{k: r[k] for k in ("loss_first", "loss_last", "val", "states", "buffer_rollouts",
                                                "goal_warmup")} for r in res["history"]],
                   "weights": digest(tr.model.state_dict()), "stop_threshold": res["stop_threshold"],
                   "best_sr_pct": res["best_sr_pct"]}
    # resume from iteration 0's last.safetensors reaches the same weights
    cfg1 = dict(cfg, out=f"{tmp}/hett_r", iterations=1)
    Trainer(TrainConfig(**cfg1), bench=make_bench()).fit(log=None)
    tr2 = Trainer(TrainConfig(**dict(cfg1, iterations=2, resume=True)), bench=make_bench())
    res2 = tr2.fit(log=None)
    out["hett_resumed"] = {"loss_last": [r["loss_last"] for r in res2["history"]],
                           "weights": digest(tr2.model.state_dict())}

    bench = make_bench(n_train=4, n_val=4)
    for kind in ("mgp", "seq2seq", "cma"):
        torch.manual_seed(0)
        bc = B.BaselineTrainConfig(kind=kind, out=f"{tmp}/{kind}", iterations=2, episodes_per_iter=4,
                                   steps_per_iter=5, batch_size=4, lr=3e-3, progress=False, max_train_actions=40,
                                   val_episodes=3, model={"d": 32, "text_dim": 16, "text_buckets": 64})
        bt = B.BaselineTrainer(bc, bench=bench)
        w0 = digest(bt.model.state_dict())
        if hasattr(bt, "teacher_seq"):
            rows = [bt.teacher_seq(i) for i in range(4)]
            inputs = [r.inputs for r in rows]
        else:
            rows = [bt.teacher_rollout(i) for i in range(4)]
            bt.ensure_features(rows)
            inputs = [np.asarray(r.feats) for r in rows]
        h = hashlib.sha256()
        for a in inputs:
            h.update(np.ascontiguousarray(a).tobytes())
        random.seed(0)

        class Picks:  # the old MGP loss draws its state with random.randrange
            def integers(self, n):
                return random.randrange(n)

        with torch.no_grad():
            loss = (bt._loss(rows) if hasattr(bt, "_loss") else bt.batch_loss(rows, Picks())).item()
        res = bt.fit(log=None)
        out[kind] = {"init_weights": w0, "teacher_inputs": h.hexdigest()[:16], "fixed_batch_loss": loss,
                     "history": [{k: r[k] for k in ("loss_first", "loss_last")} | {"sr_pct": r["val"]["sr_pct"],
                                 "ne_m": r["val"]["ne_m"]} for r in res["history"]]}
OUT.write_text(json.dumps(out, indent=1))
print(json.dumps(out, indent=1))
