"""dagger.py, the parts both trainers share: student rollouts through fly_batch, batch draws, the
weights' moving average, model selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hett_uav.citynav.env import fly_batch
from hett_uav.policy.baselines import make_agent
from hett_uav.policy.dagger import BestKeeper, WeightAverage, draw_batch, fly_students

from .fake_city import make_bench


def test_fly_students_is_fly_batch_in_chunks():
    bench = make_bench(n_train=4, n_val=3)
    tasks = bench.tasks("train_seen")
    chunked = fly_students(make_agent("oracle"), bench, tasks, batch_size=3)
    whole = fly_batch(make_agent("oracle"), bench, tasks)
    assert len(chunked) == len(tasks) == 4
    assert [f.trajectory for f in chunked] == [f.trajectory for f in whole]
    assert all(f.terminated and f.end_reason == "at_target" for f in chunked)


def test_draw_batch_is_seeded_and_distinct():
    a = draw_batch(10, 4, np.random.default_rng(3))
    assert list(a) == list(draw_batch(10, 4, np.random.default_rng(3)))
    assert len(set(a.tolist())) == 4
    assert sorted(draw_batch(3, 8, np.random.default_rng(0))) == [0, 1, 2]


def test_weight_average_follows_applies_and_restores():
    net = torch.nn.Linear(2, 1)
    frozen = torch.nn.Linear(2, 1).requires_grad_(False)
    net.add_module("frozen", frozen)
    ema = WeightAverage(0.5)
    assert not ema.started
    ema.update(net)  # starts at the current weights
    w0 = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(2.0)
    ema.update(net)
    torch.testing.assert_close(ema.tensors["weight"], w0 + 1.0)  # halfway (decay 0.5)
    assert "frozen.weight" not in ema.tensors  # only trained weights are averaged
    with ema.applied(net):
        torch.testing.assert_close(net.weight, w0 + 1.0)
    torch.testing.assert_close(net.weight, w0 + 2.0)
    back = WeightAverage(0.5)
    back.load(ema.state(), "cpu")
    torch.testing.assert_close(back.tensors["weight"], ema.tensors["weight"])
    off = WeightAverage(0.0)
    off.update(net)
    assert not off.started and off.state() == {}
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(1.0)


def test_best_keeper_prefers_sr_then_ne():
    best = BestKeeper()
    assert best.offer(0.0, 80.0) and (best.sr_pct, best.ne_m) == (0.0, 80.0)
    assert not best.offer(0.0, 90.0) and best.offer(0.0, 70.0)
    assert best.offer(10.0, 200.0) and not best.offer(10.0, 200.0)
    assert BestKeeper(5.0, math.inf).offer(5.0, 1e9)
