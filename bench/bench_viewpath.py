"""What the view path costs a view, against the CPU recipe's frozen Darknet, measured in the same run.

    python bench/bench_viewpath.py [--views 64] [--batch 16] [--threads 1] [--repeats 3] [--checkpoint CK]

Times the forward pass (no gradient, eval mode) of the view path (`policy.viewpath`, with the parsed
colour cue channels as `scripts/probe_fine_heading.py` trains it) on 112 px inputs and of the CPU default's
Darknet (0.25 width, built with `view_encoder="darknet"` whatever `HettConfig`'s default) on 224 px views,
both from random inputs (the cost does not depend on the values), and prints milliseconds per view (best of
`--repeats`), their ratio, and each one's multiply-adds per view (conv layers, by forward hooks).
`--checkpoint`: the view path of that HETT checkpoint instead, against its Darknet, or, for a checkpoint
whose view path is its only view encoder (no Darknet in the model), against the CPU default's Darknet
built fresh as above. On a loaded machine the
times are noisy; the ratio, measured back to back, is the figure to read. Asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from hett_uav.errors import HettError
from hett_uav.policy.darknet import Darknet53
from hett_uav.policy.model import IMAGE_PX, HettConfig
from hett_uav.policy.text import Vocabulary
from hett_uav.policy.viewpath import ViewPath, ViewPathConfig, view_macs

INSTRUCTION = "the target is the red car parked north of the church"


def _conv_macs(module: torch.nn.Module, x: torch.Tensor) -> int:
    total = 0

    def hook(mod, _inp, out):
        nonlocal total
        total += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, torch.nn.Conv2d)]
    try:
        with torch.no_grad():
            module(x)
    finally:
        for h in handles:
            h.remove()
    return total


def ms_per_view(fn, n_views: int, batch: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        with torch.no_grad():
            for _ in range(0, n_views, batch):
                fn()
        best = min(best, (time.perf_counter() - t0) / (n_views // batch * batch))
    return 1000.0 * best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--checkpoint", help="a HETT checkpoint: time its view path (default: a fresh one)")
    a = ap.parse_args(argv)
    if a.views < a.batch or a.batch < 1 or a.repeats < 1:
        ap.error("need --views >= --batch >= 1 and --repeats >= 1")
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    try:
        vp, vp_label, darknet, dk_label = _encoders(a.checkpoint)
    except HettError as exc:
        print(f"bench_viewpath: {exc}", file=sys.stderr)
        return exc.exit_code
    s = vp.config.image_px
    vp_in, tokens = torch.rand(a.batch, 4, s, s), vp.tokenize([INSTRUCTION] * a.batch)
    dk_in = torch.rand(a.batch, 4, IMAGE_PX, IMAGE_PX)
    t_vp = ms_per_view(lambda: vp(vp_in, tokens), a.views, a.batch, a.repeats)
    t_dk = ms_per_view(lambda: darknet(dk_in), a.views, a.batch, a.repeats)
    m_vp, m_dk = view_macs(vp), _conv_macs(darknet, dk_in[:1])
    print(f"threads {a.threads}, batch {a.batch}, best of {a.repeats} x {a.views} views")
    width = max(len(vp_label), len(dk_label)) + 1
    print(f"{vp_label + ':':<{width}} {t_vp:7.2f} ms/view, {m_vp / 1e6:6.1f} M multiply-adds/view, "
          f"{vp.num_params()} parameters")
    print(f"{dk_label + ':':<{width}} {t_dk:7.2f} ms/view, {m_dk / 1e6:6.1f} M multiply-adds/view")
    print(f"view path / Darknet: time {t_vp / t_dk:.2f}, multiply-adds {m_vp / m_dk:.2f}")
    return 0


def _encoders(checkpoint: str | None) -> tuple[ViewPath, str, torch.nn.Module, str]:
    """(view path, its label, Darknet, its label): fresh ones, or a HETT checkpoint's (see the docstring)."""
    if checkpoint is None:
        vp = ViewPath(ViewPathConfig(cue_channels=True), Vocabulary.build([INSTRUCTION]))
        return (vp.eval(), f"view path ({vp.config.image_px} px, cue channels)", _darknet(HettConfig()),
                f"Darknet (CPU default, {IMAGE_PX} px)")
    from hett_uav.policy.checkpoint import load_checkpoint

    model = load_checkpoint(checkpoint).model
    if model.viewpath is None:
        raise HettError(f"{checkpoint}: this HETT model has no view path (view_path false): nothing to time")
    cue = ", cue channels" if model.viewpath.config.cue_channels else ""
    vp_label = f"its view path ({model.viewpath.config.image_px} px{cue})"
    if model.darknet is not None:
        return model.viewpath.eval(), vp_label, model.darknet.eval(), f"its Darknet ({IMAGE_PX} px)"
    print(f"{checkpoint}: no Darknet in this model (view_encoder 'viewpath'); timed against the CPU default's "
          f"Darknet, built fresh")
    return model.viewpath.eval(), vp_label, _darknet(HettConfig()), f"Darknet (CPU default, {IMAGE_PX} px)"


def _darknet(cfg: HettConfig) -> torch.nn.Module:
    """The Darknet `HettModel` builds for `cfg` with view_encoder "darknet" (its width, depth, channels)."""
    return Darknet53(4, cfg.darknet_width, cfg.darknet_depth, cfg.visual_channels).eval()


if __name__ == "__main__":
    raise SystemExit(main())
