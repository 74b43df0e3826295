"""The inference-only Darknet (policy/inference.py): batch norms folded into the convolutions, the same
features."""

from __future__ import annotations

import torch

from hett_uav.policy.darknet import ConvBN, Darknet53
from hett_uav.policy.inference import fused_darknet


def test_fused_darknet_gives_the_same_features_with_no_batch_norm():
    torch.manual_seed(0)
    net = Darknet53(4, 0.125, (0, 1, 1, 1, 0), 32)
    with torch.no_grad():  # batch norms that are not the identity, as after calibration
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    net.eval()
    fused = fused_darknet(net)
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, ConvBN)) for m in fused.modules())
    x = torch.rand(3, 4, 224, 224)
    with torch.no_grad():
        want, got = net(x), fused(x)
    assert want.shape == got.shape == (3, 32, 7, 7)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert net.training is False and any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
