"""Inference-only speed-ups for evaluating a fixed checkpoint: the same network, fewer operations.

`fused_darknet(darknet)` is a copy of a Darknet53 whose batch norms (in eval mode, an affine map per
channel) are folded into the preceding convolutions, so each ConvBN layer runs one conv and one leaky
ReLU instead of conv, batch norm and leaky ReLU. The output equals the original's up to float rounding
(`tests/policy/test_inference.py`). It is a snapshot: weights changed afterwards (training) are not
seen, so `PolicyBatch(fuse_darknet=True)` is for evaluating a loaded checkpoint (`hett-uav eval`), not
for DAgger's rollouts of the network being trained.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from hett_uav.policy.darknet import ConvBN, Darknet53


class _FusedConvBN(nn.Module):
    def __init__(self, layer: ConvBN):
        super().__init__()
        self.conv = fuse_conv_bn_eval(layer.conv.eval(), layer.bn.eval())
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(x))


def fused_darknet(darknet: Darknet53) -> Darknet53:
    """An eval-mode copy of `darknet` with every conv + batch norm pair folded into one conv."""
    net = copy.deepcopy(darknet).eval()

    def fold(module: nn.Module) -> None:
        for name, child in module.named_children():
            if isinstance(child, ConvBN):
                setattr(module, name, _FusedConvBN(child))
            else:
                fold(child)

    fold(net)
    for p in net.parameters():
        p.requires_grad_(False)
    return net
