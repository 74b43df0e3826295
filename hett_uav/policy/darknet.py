"""Darknet-53 (YOLOv3's backbone) for RGB-D views, with a width/depth-scaled variant and a .weights loader.

Architecture (Redmon & Farhadi 2018, darknet53.cfg), every conv = Conv(no bias) + BatchNorm + LeakyReLU(0.1):

    stem   conv 3x3,   32                          224 -> 224
    stage1 conv 3x3 s2, 64   + 1 x residual(32, 64)    -> 112
    stage2 conv 3x3 s2, 128  + 2 x residual(64, 128)   ->  56
    stage3 conv 3x3 s2, 256  + 8 x residual(128, 256)  ->  28
    stage4 conv 3x3 s2, 512  + 8 x residual(256, 512)  ->  14
    stage5 conv 3x3 s2, 1024 + 4 x residual(512, 1024) ->   7
    residual(c/2, c) = x + conv3x3_c(conv1x1_{c/2}(x))

That is 52 convolutions and 40.6 M parameters; at 224 x 224 the last stage is 1024 x 7 x 7 (stage 4 is
512 x 14 x 14). The "512 x 7 x 7 at 224" feature map the HETT paper uses is therefore produced here by
the full backbone followed by a 1x1 conv-BN-leaky *neck* 1024 -> 512 (0.5 M parameters, 41.1 M in
total), rather than by cutting the backbone at stage 4 (which would be 14 x 14 and drop 26 M parameters).
The neck is not part of any Darknet file and always starts from random initialisation.

RGB-D input: the stem takes 4 channels (R, G, B in [0, 1], depth / 200). Darknet files hold a 3-channel
stem; the loader copies it into the RGB slice and initialises the depth slice with the mean of the RGB
filters, so a pretrained backbone responds to depth edges from the start.

`width` multiplies every channel count (rounded to a multiple of 8, at least 8) and `depth` gives the
residual blocks per stage; `Darknet53(width=1.0, depth=(1, 2, 8, 8, 4))` is the real network.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from hett_uav.errors import HettError

FULL_DEPTH = (1, 2, 8, 8, 4)
BASE_CHANNELS = (32, 64, 128, 256, 512, 1024)  # stem, stage1..stage5


class DarknetWeightsError(HettError):
    """A Darknet .weights file that cannot be loaded into this network."""


def scaled_channels(c: int, width: float) -> int:
    """Channel count `c * width`, rounded to a multiple of 8, at least 8."""
    return max(8, int(round(c * width / 8.0)) * 8)


class ConvBN(nn.Module):
    """Darknet's convolutional layer: conv (no bias) -> batch norm -> leaky ReLU(0.1)."""

    def __init__(self, c_in: int, c_out: int, k: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, stride, padding=k // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=1e-5, momentum=0.01)
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class Residual(nn.Module):
    """x + conv3x3_c(conv1x1_{c/2}(x)); the two convs appear in this order in a .weights file."""

    def __init__(self, c: int):
        super().__init__()
        self.reduce = ConvBN(c, c // 2, 1)
        self.expand = ConvBN(c // 2, c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.expand(self.reduce(x))


class Darknet53(nn.Module):
    """Darknet-53 backbone + 1x1 neck: (B, in_channels, H, W) -> (B, out_channels, H/32, W/32)."""

    def __init__(
        self,
        in_channels: int = 4,
        width: float = 1.0,
        depth: Sequence[int] = FULL_DEPTH,
        out_channels: int = 512,
    ):
        super().__init__()
        if len(depth) != 5 or any(int(d) < 0 for d in depth):
            raise ValueError(f"Darknet53 depth must be 5 non-negative block counts, got {tuple(depth)}")
        if width <= 0:
            raise ValueError(f"Darknet53 width must be positive, got {width}")
        ch = [scaled_channels(c, width) for c in BASE_CHANNELS]
        self.in_channels = in_channels
        self.stem = ConvBN(in_channels, ch[0], 3)
        stages = []
        for i, n_blocks in enumerate(depth):
            layers = [ConvBN(ch[i], ch[i + 1], 3, stride=2)]
            layers += [Residual(ch[i + 1]) for _ in range(int(n_blocks))]
            stages.append(nn.Sequential(*layers))
        self.stages = nn.Sequential(*stages)
        self.neck = ConvBN(ch[5], out_channels, 1)
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)  # (B, c0, H, W)
        x = self.stages(x)  # (B, c5, H/32, W/32)
        return self.neck(x)  # (B, out_channels, H/32, W/32)

    def backbone_convs(self) -> list[ConvBN]:
        """The backbone's conv layers in Darknet file order (52 for the real network; neck excluded)."""
        convs: list[ConvBN] = [self.stem]
        for stage in self.stages:
            for layer in stage:
                if isinstance(layer, Residual):
                    convs += [layer.reduce, layer.expand]
                else:
                    convs.append(layer)
        return convs


def calibrate_batch_norm(net: nn.Module, views: torch.Tensor, device: torch.device | str | None = None,
                         batch: int = 16) -> None:
    """Replace the batch-norm statistics of `net` by their cumulative average over `views` (no gradient),
    then leave it in eval mode: how a frozen encoder is given statistics of the views it will encode."""
    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    net.train()
    with torch.no_grad():
        for lo in range(0, len(views), batch):
            net(views[lo: lo + batch].to(device=device, dtype=torch.float32))
    for m, mom in zip(bns, saved, strict=True):
        m.momentum = mom
    net.eval()


@dataclass(frozen=True)
class DarknetLoadReport:
    """What `load_darknet_weights` did: header version, convs loaded, floats left unread in the file."""

    version: tuple[int, int, int]
    images_seen: int
    convs_loaded: int
    floats_left: int


def load_darknet_weights(net: Darknet53, path: str | Path) -> DarknetLoadReport:
    """Load the backbone of a Darknet/YOLOv3 `.weights` file (darknet53.conv.74, darknet53.weights,
    yolov3.weights) into `net`, in place.

    Binary format: int32 major, minor, revision; images seen as int64 when major*10+minor >= 2 (else
    int32); then for each conv layer in cfg order, with batch norm: beta, gamma, running mean, running
    variance (each c_out float32), then the c_out x c_in x k x k kernel. Only the first
    `len(net.backbone_convs())` convs are read; what follows (a classifier or the YOLO heads) is left,
    and its size returned. The 3-channel stem of the file fills the RGB slice of a 4-channel stem.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DarknetWeightsError(f"{path}: cannot read Darknet weights: {e.strerror}") from e
    if len(raw) < 16:
        raise DarknetWeightsError(f"{path}: {len(raw)} bytes is too short for a Darknet .weights header")
    major, minor, revision = (int(v) for v in np.frombuffer(raw, dtype="<i4", count=3))
    if not (0 <= major < 1000 and 0 <= minor < 1000):
        raise DarknetWeightsError(f"{path}: header version {major}.{minor} is not a Darknet .weights file")
    wide_seen = major * 10 + minor >= 2
    seen = int(np.frombuffer(raw, dtype="<i8" if wide_seen else "<i4", count=1, offset=12)[0])
    offset = 20 if wide_seen else 16
    if (len(raw) - offset) % 4:
        raise DarknetWeightsError(f"{path}: body is not a whole number of float32 values")
    floats = np.frombuffer(raw, dtype="<f4", offset=offset)

    pos = 0
    convs = net.backbone_convs()
    with torch.no_grad():
        for i, layer in enumerate(convs):
            w = layer.conv.weight
            c_out, c_in, kh, kw = w.shape
            c_in_file = 3 if (i == 0 and c_in == 4) else c_in
            need = 4 * c_out + c_out * c_in_file * kh * kw
            if pos + need > floats.size:
                raise DarknetWeightsError(
                    f"{path}: file ends inside conv {i} of {len(convs)} (needs {need} floats, "
                    f"{floats.size - pos} left): not a Darknet-53 file of this width/depth"
                )
            beta, gamma, mean, var = (floats[pos + k * c_out: pos + (k + 1) * c_out] for k in range(4))
            pos += 4 * c_out
            kernel = floats[pos: pos + c_out * c_in_file * kh * kw].reshape(c_out, c_in_file, kh, kw)
            pos += kernel.size
            if not (np.all(np.isfinite(kernel)) and np.all(var >= 0)):
                raise DarknetWeightsError(
                    f"{path}: conv {i} has non-finite weights or negative variance: misaligned, "
                    f"not a Darknet-53 file of this width/depth"
                )
            layer.bn.bias.copy_(torch.from_numpy(beta.copy()))
            layer.bn.weight.copy_(torch.from_numpy(gamma.copy()))
            layer.bn.running_mean.copy_(torch.from_numpy(mean.copy()))
            layer.bn.running_var.copy_(torch.from_numpy(var.copy()))
            k = torch.from_numpy(kernel.copy())
            if c_in_file != c_in:
                k = torch.cat([k, k.mean(dim=1, keepdim=True).expand(c_out, c_in - c_in_file, kh, kw)], 1)
            w.copy_(k)
    return DarknetLoadReport((major, minor, revision), seen, len(convs), int(floats.size - pos))
