"""The view path: a small CNN that says where in the camera view the described target is (a
heatmap).

Issue 10's answer to the blind fine stage (a random, frozen Darknet whose 7 x 7 cells hold ~30
cars). Input: the view at 112 px, RGB + height above ground ((z - ground level) - depth, the cue
that separates a car from the asphalt) + pixel coordinates. The instruction conditions it token by
token:

    E      = HashedTextEncoder(instruction)              (B, N, d)   mask (B, N)
    Q      = Attention(learned queries (K), E)           (B, K, d)   attention over the tokens
    colour = sigmoid(Linear(Q_0..Q_{P-1}))               (B, P, 3)   P colour prototypes read off the text
    S_p    = exp(-|rgb - colour_p|^2 / 2 sigma_p^2)      (B, P, H, W) per-pixel similarity maps
    FiLM   = Linear(Q) -> (gamma, beta) per conv layer               conditions every conv stage
    H      = conv stack([rgb, height, coords, S]) + FiLM (B, 1, 56, 56) logits: "the target is here"

With `cue_channels` the colour and kind parsed from the instruction (`policy.cue`) enter too: each
pixel's similarity to the described car / roof colour and soft height bands (`cue_maps`) as input
channels, the cue into the FiLM. Everything else (word vectors, queries, prototypes, convs) is learned end
to end from near-target walks (`viewpath_train`: cross-entropy on the target's cell, optionally spread
over its neighbours, 90-degree rotation augmentation).
`heading_of(logits)` turns the heatmap into the fine stage's command: the turn towards the best
cell.
`ViewPathFeatures` summarises the heatmap for a transformer (expected offset, peak, spread): the
token HETT's fine stage reads when `HettConfig.view_path` is on (`hett_view_input` makes its input from
HETT's preprocessed views).

    hett-uav train-viewpath --out runs/viewpath.safetensors     # train it (viewpath_train.train_view_path)
    hett-uav train --view-path-init runs/viewpath.safetensors    # HETT whose fine stage reads its heatmap
    python scripts/probe_fine_heading.py --encoder viewpath     # the same training, beside the rule's errors
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hett_uav.errors import HettError
from hett_uav.io import config_from_dict
from hett_uav.policy.cue import parse_target
from hett_uav.policy.text import HashedTextEncoder, Vocabulary

HEIGHT_SCALE_M = 10.0
CUE_DIM = 5  # cue vector: RGB / 255 of the described colour, is-car, is-roof
N_CUE_CHANNELS = 5  # car colour, roof chromaticity, roof brightness, car height band, roof height band
CAR_RGB_SIGMA = 28.0 / 255.0
ROOF_CHROM_SIGMA = 0.03


class ViewPathError(HettError):
    """A view-path config or input that cannot be used."""


@dataclass
class ViewPathConfig:
    image_px: int = 112
    grid: int = 56  # heatmap side (the conv stack halves the image once)
    channels: int = 16
    text_dim: int = 32
    text_buckets: int = 4096
    max_tokens: int = 64
    queries: int = 4  # K attention queries over the tokens
    prototypes: int = 2  # P colour prototypes (from the first P queries)
    # the parsed cue (`policy.cue`) as input: each pixel's similarity to the described car / roof colour,
    # soft height bands (car 0.8-2.8 m, roof > 3 m above ground) and the cue's kind into the FiLM
    cue_channels: bool = False

    def __post_init__(self) -> None:
        if self.image_px != 2 * self.grid:
            raise ViewPathError(f"image_px ({self.image_px}) must be 2 x grid ({self.grid})")
        if not 1 <= self.prototypes <= self.queries:
            raise ViewPathError(
                f"prototypes must be in 1..queries ({self.queries}), got {self.prototypes}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ViewPathConfig:
        return config_from_dict(cls, d, ViewPathError, "view path config")


def view_input(
    rgb: np.ndarray, depth_m: np.ndarray, alt_agl_m: float, size: int = 112
) -> np.ndarray:
    """(size, size, 4) float16: RGB / 255 and height above ground / 10 m (0 where depth is
    unknown)."""
    img = (
        cv2.resize(np.asarray(rgb), (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
        / 255.0
    )
    d = np.asarray(depth_m, np.float32)
    hag = np.where(d > 0, np.float32(alt_agl_m) - d, np.float32(0.0))
    hag = cv2.resize(hag, (size, size), interpolation=cv2.INTER_AREA) / HEIGHT_SCALE_M
    return np.concatenate([img, np.clip(hag, 0.0, 5.0)[..., None]], -1).astype(np.float16)


def hett_view_input(view: torch.Tensor, alt_agl_m: torch.Tensor, size: int = 112,
                    depth_scale_m: float = 200.0) -> torch.Tensor:
    """`view_input` from HETT's preprocessed views (B, 4, 224, 224: RGB / 255, depth / depth_scale_m) and the
    altitude above the ground (B,): (B, 4, size, size), RGB and height above ground / 10 m, area-resized."""
    rgb, depth_m = view[:, :3].float(), view[:, 3:4].float() * depth_scale_m
    hag = torch.where(depth_m > 0, alt_agl_m.float().view(-1, 1, 1, 1) - depth_m, torch.zeros_like(depth_m))
    return torch.cat([area_halve(rgb, size), (area_halve(hag, size) / HEIGHT_SCALE_M).clamp(0.0, 5.0)], 1)


def area_halve(x: torch.Tensor, size: int) -> torch.Tensor:
    """`F.adaptive_avg_pool2d(x, size)` of maps (B, C, H, W), bit for bit, and for the view path's 224 -> 112 px
    (H = W = 2 size) about twice as fast: each 2 x 2 block summed in the pool kernel's order, over 4."""
    if x.shape[-2:] != (2 * size, 2 * size):
        return F.adaptive_avg_pool2d(x, size)
    return (((x[..., 0::2, 0::2] + x[..., 0::2, 1::2]) + x[..., 1::2, 0::2]) + x[..., 1::2, 1::2]) / 4.0


# Views per pass of the pixel stage (`in_view_chunks`). A batch of 16 views' 112 px activations (13 MB a layer)
# overflow the core's cache and ran the conv stack 2.3 x slower than 2 views at a time; a convolution, a
# GroupNorm and the elementwise maps give every view the same bits whatever the batch (the 1 x 1 output
# convolution and the text side's linear layers do not: they stay one call over the batch).
VIEW_CHUNK = 2


def exact_shortcuts() -> bool:
    """Whether the evaluation's shortcuts (`in_view_chunks`, `model.Block.forward_rows`) run: outside autograd
    (training's gradients keep the plain computation) and on one torch thread, as `hett-uav eval` and its
    workers run. Their bits were measured equal to the plain computation's there; with more threads the
    matrix products split rows between threads by the batch's size, and they are left as they were."""
    return not torch.is_grad_enabled() and torch.get_num_threads() == 1


def in_view_chunks(fn, *rows: torch.Tensor) -> torch.Tensor:
    """fn(*rows), VIEW_CHUNK rows at a time when `exact_shortcuts` (the pixel stages: the same bits, faster)."""
    b = rows[0].shape[0]
    if b <= VIEW_CHUNK or not exact_shortcuts():
        return fn(*rows)
    return torch.cat([fn(*(t[i:i + VIEW_CHUNK] for t in rows)) for i in range(0, b, VIEW_CHUNK)])


class _FiLMConv(nn.Module):
    def __init__(self, c_in: int, c_out: int, dilation: int = 1, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride, padding=dilation, dilation=dilation)
        self.norm = nn.GroupNorm(4, c_out)

    def forward(self, x, gamma, beta):
        x = self.norm(self.conv(x))
        if torch.is_grad_enabled():
            return F.relu(x * (1.0 + gamma[..., None, None]) + beta[..., None, None])
        # inference: the same arithmetic in place (no 112 px temporaries; bit for bit the same)
        return x.mul_(1.0 + gamma[..., None, None]).add_(beta[..., None, None]).relu_()


class ViewPath(nn.Module):
    """(view (B, 4, S, S), instruction tokens) -> heatmap logits (B, G*G) over the view's cells."""

    def __init__(self, config: ViewPathConfig, vocab: Vocabulary):
        super().__init__()
        self.config = c = config
        self.text = HashedTextEncoder(vocab, c.text_dim, c.text_buckets, c.max_tokens)
        self.queries = nn.Parameter(torch.randn(c.queries, c.text_dim) * 0.5)
        self.key = nn.Linear(c.text_dim, c.text_dim)
        self.value = nn.Linear(c.text_dim, c.text_dim)
        self.proto = nn.Linear(c.text_dim, 4)  # RGB + log sigma per prototype query
        ch = c.channels
        n_in = 4 + 2 + c.prototypes + (N_CUE_CHANNELS if c.cue_channels else 0)
        self.layers = nn.ModuleList(
            [
                _FiLMConv(n_in, ch),
                _FiLMConv(ch, ch, stride=2),
                _FiLMConv(ch, ch),
                _FiLMConv(ch, ch, dilation=2),
                _FiLMConv(ch, ch, dilation=4),
            ]
        )
        film_in = c.queries * c.text_dim + (CUE_DIM if c.cue_channels else 0)
        self.film = nn.Linear(film_in, 2 * ch * len(self.layers))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.out = nn.Conv2d(ch, 1, 1)
        yy, xx = torch.meshgrid(
            torch.linspace(-1, 1, c.image_px), torch.linspace(-1, 1, c.image_px), indexing="ij"
        )
        self.register_buffer("coords", torch.stack([yy, xx])[None], persistent=False)

    def tokenize(self, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        """The text encoder's tokens, plus tokens["cue"] (B, CUE_DIM) when the config has cue_channels."""
        tokens = self.text.tokenize(list(instructions))
        if self.config.cue_channels:
            tokens["cue"] = torch.stack([cue_vector(t) for t in instructions])
        return tokens

    def attend(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q (B, K, d): the K queries' attention over the tokens, weights (B, K, N))."""
        e, mask = self.text(tokens)
        scores = torch.einsum("kd,bnd->bkn", self.queries, self.key(e)) / math.sqrt(e.shape[-1])
        scores = scores.masked_fill(~mask[:, None, :], -1e4)
        w = scores.softmax(-1)
        return torch.einsum("bkn,bnd->bkd", w, self.value(e)), w

    def forward(self, view: torch.Tensor, tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        """Heatmap logits (B, G*G) of views (B, 4, S, S) for `tokenize` tokens."""
        return self.forward_maps(view, tokens)[1]

    def forward_maps(self, view: torch.Tensor, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(last feature map (B, channels, G, G), heatmap logits (B, G*G)): the feature map is what HETT reads
        as its visual tokens when the view path is its view encoder (`HettConfig.view_encoder`)."""
        feats = in_view_chunks(self.pixels, view, *self.condition(tokens))
        return feats, self.out(feats).flatten(1)  # (B, ch, G, G), (B, G*G)

    def condition(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """The text side, one call over the batch: prototype colours (B, P, 3), their inverse variances (B, P),
        FiLM (B, layers, 2, channels) and, with cue_channels, the cue (B, CUE_DIM): `pixels`' conditioning."""
        c = self.config
        cue = None
        if c.cue_channels:
            if "cue" not in tokens:
                raise ViewPathError("this view path has cue_channels: tokenize the instructions with its tokenize()")
            cue = tokens["cue"]
        q, _ = self.attend(tokens)
        pr = self.proto(q[:, : c.prototypes])  # (B, P, 4)
        colour = torch.sigmoid(pr[..., :3])
        inv_var = torch.exp(-2.0 * (pr[..., 3] - 2.0))  # sigma starts near e^-2 ~ 0.14 (36 RGB units)
        film_in = q.flatten(1) if cue is None else torch.cat([q.flatten(1), cue], 1)
        film = self.film(film_in).view(q.shape[0], len(self.layers), 2, -1)
        return (colour, inv_var, film) if cue is None else (colour, inv_var, film, cue)

    def pixels(self, view: torch.Tensor, colour: torch.Tensor, inv_var: torch.Tensor, film: torch.Tensor,
               cue: torch.Tensor | None = None) -> torch.Tensor:
        """The last feature map (B, channels, G, G) of views (B, 4, S, S) under their `condition`."""
        x = view.float()
        diff = x[:, None, :3] - colour[..., None, None]  # (B, P, 3, S, S)
        sim = torch.exp(-0.5 * (diff**2).sum(2) * inv_var[..., None, None])  # (B, P, S, S)
        parts = [x, self.coords.expand(x.shape[0], -1, -1, -1), sim]
        if cue is not None:
            parts.append(cue_maps(x, cue))
        h = torch.cat(parts, 1)
        for k, layer in enumerate(self.layers):
            h = layer(h, film[:, k, 0], film[:, k, 1])
        return h

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def cue_vector(instruction: str) -> torch.Tensor:
    """(CUE_DIM,): the described colour (RGB / 255) and kind (is-car, is-roof) parsed from the text; zeros
    when the instruction names no colour of a car or roof."""
    cue = parse_target(instruction)
    if cue.rgb is None:
        return torch.zeros(CUE_DIM)
    r, g, b = (v / 255.0 for v in cue.rgb)
    return torch.tensor([r, g, b, float(cue.kind == "Car"), float(cue.kind == "Building")])


def cue_maps(view: torch.Tensor, cue: torch.Tensor) -> torch.Tensor:
    """(B, N_CUE_CHANNELS, S, S) per-pixel evidence for the cue from a view (B, 4, S, S): similarity to the car
    colour (Gaussian in RGB, sigma 28 units), to the roof's chromaticity (sigma 0.03) and brightness (log ratio,
    sigma 0.3), each zero unless the cue is of that kind, and soft height bands: 0.8-2.8 m (cars), > 3 m (roofs)."""
    rgb, hag_m = view[:, :3], view[:, 3:4] * HEIGHT_SCALE_M
    col = cue[:, :3, None, None]
    is_car, is_roof = cue[:, 3, None, None, None], cue[:, 4, None, None, None]
    car = torch.exp(-0.5 * ((rgb - col) ** 2).sum(1, keepdim=True) / CAR_RGB_SIGMA**2) * is_car
    chrom = rgb / (rgb.sum(1, keepdim=True) + 1e-2) - col / (col.sum(1, keepdim=True) + 1e-2)
    roof = torch.exp(-0.5 * (chrom**2).sum(1, keepdim=True) / ROOF_CHROM_SIGMA**2) * is_roof
    ratio = torch.log((rgb.mean(1, keepdim=True) + 1e-2) / (col.mean(1, keepdim=True) + 1e-2))
    bright = torch.exp(-0.5 * (ratio / 0.3) ** 2) * is_roof
    car_band = torch.sigmoid((hag_m - 0.8) / 0.2) * torch.sigmoid((2.8 - hag_m) / 0.2)
    roof_band = torch.sigmoid((hag_m - 3.0) / 0.5)
    return torch.cat([car, roof, bright, car_band, roof_band], 1)


def view_macs(net: ViewPath) -> int:
    """Multiply-adds of the view path's convolutions for one view (a forward with hooks on a zero view)."""
    total = 0

    def hook(mod, _inp, out):
        nonlocal total
        total += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d)]
    try:
        s = net.config.image_px
        with torch.no_grad():
            net(torch.zeros(1, 4, s, s), net.tokenize(["a red car"]))
    finally:
        for h in handles:
            h.remove()
    return total


# -------------------------------------------------------------------------------------------------
# geometry: cells <-> (forward, left) in the view


def cell_offsets(grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(forward, left) of each cell centre in half-sides (image top = forward, image left =
    left)."""
    idx = torch.arange(grid * grid)
    rows, cols = (idx // grid).float(), (idx % grid).float()
    return 1.0 - (2 * rows + 1) / grid, 1.0 - (2 * cols + 1) / grid


def target_cell(fwd_m: float, left_m: float, half_m: float, grid: int) -> int:
    """The heatmap cell holding a point (forward, left) metres from the view centre; -1 outside the
    view."""
    row = (half_m - fwd_m) / (2 * half_m) * grid
    col = (half_m - left_m) / (2 * half_m) * grid
    if 0 <= row < grid and 0 <= col < grid:
        return int(row) * grid + int(col)
    return -1


def heading_of(logits: torch.Tensor, grid: int) -> torch.Tensor:
    """The turn (rad, CCW +) towards the best cell of each heatmap (B, G*G) -> (B,)."""
    fwd, left = cell_offsets(grid)
    i = logits.argmax(1)
    return torch.atan2(left.to(logits.device)[i], fwd.to(logits.device)[i])


def rotate90(
    view: torch.Tensor, cells: torch.Tensor, k: int, grid: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate views (B, C, S, S) k quarter turns counter-clockwise and their target cells with
    them."""
    if k % 4 == 0:
        return view, cells
    view = torch.rot90(view, k, dims=(2, 3))
    r, c = cells // grid, cells % grid
    for _ in range(k % 4):  # a CCW quarter turn takes (r, c) to (G - 1 - c, r)
        r, c = grid - 1 - c, r
    return view, torch.where(cells >= 0, r * grid + c, cells)


class ViewPathFeatures(nn.Module):
    """A heatmap as one D-wide token: expected (forward, left), the peak's (forward, left), peak
    probability and entropy, and the (sin, cos) of the turn to the peak and to the expected offset, through
    an MLP (what HETT's fine stage reads when view_path is on)."""

    N_SUMMARY = 10

    def __init__(self, grid: int, d_model: int):
        super().__init__()
        fwd, left = cell_offsets(grid)
        self.register_buffer("fwd", fwd, persistent=False)
        self.register_buffer("left", left, persistent=False)
        self.mlp = nn.Sequential(
            nn.Linear(self.N_SUMMARY, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )

    def peak_turn_rad(self, logits: torch.Tensor) -> torch.Tensor:
        """The turn (B,), left positive, towards the peak cell of heatmap logits (B, G*G)."""
        return self._turn_to_cell(logits.softmax(-1).argmax(-1))

    def _turn_to_cell(self, i: torch.Tensor) -> torch.Tensor:
        return torch.atan2(self.left[i], self.fwd[i])

    def summary(self, logits: torch.Tensor) -> torch.Tensor:
        p = logits.softmax(-1)
        i = p.argmax(-1)
        ent = -(p * torch.log(p + 1e-9)).sum(-1) / math.log(p.shape[-1])
        e_fwd, e_left = (p * self.fwd).sum(-1), (p * self.left).sum(-1)
        peak_turn = self._turn_to_cell(i)
        mean_turn = torch.atan2(e_left, e_fwd)
        return torch.stack(
            [e_fwd, e_left, self.fwd[i], self.left[i], p.max(-1).values, ent,
             torch.sin(peak_turn), torch.cos(peak_turn), torch.sin(mean_turn), torch.cos(mean_turn)],
            -1,
        )

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.summary(logits))


def save_viewpath(path, net: ViewPath, meta: dict | None = None) -> None:
    """The view path's weights (safetensors) with its config and vocabulary in the metadata,
    atomically."""
    import json

    from safetensors.torch import save

    from hett_uav.io import atomic_write

    tensors = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
    md = {
        "kind": "hett-viewpath",
        "config": json.dumps(net.config.to_dict()),
        "vocab": json.dumps(net.text.vocab.to_json()),
        "meta": json.dumps(meta or {}),
    }
    with atomic_write(path, "wb") as f:
        f.write(save(tensors, metadata=md))


def load_viewpath(path) -> ViewPath:
    """A view path saved by `save_viewpath`, in eval mode; ViewPathError when the file is not
    one."""
    import json

    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "pt") as f:
            md = f.metadata() or {}
            if md.get("kind") != "hett-viewpath":
                raise ViewPathError(f"{path} is not a view path checkpoint")
            # safe_open has keys() but no __iter__
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except (OSError, ValueError, SafetensorError) as e:
        raise ViewPathError(f"cannot read view path checkpoint {path}: {e}") from e
    net = ViewPath(
        ViewPathConfig.from_dict(json.loads(md["config"])),
        Vocabulary.from_json(json.loads(md["vocab"])),
    )
    net.load_state_dict(state)
    net.meta = json.loads(md.get("meta", "{}"))  # what the training run recorded (steps, walks, rows, args)
    return net.eval()
