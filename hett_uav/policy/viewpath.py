"""The view path: a small CNN that says where in the camera view the described target is (a
heatmap).

Issue 10's answer to the blind fine stage (a random, frozen Darknet whose 7 x 7 cells hold ~30
cars). Input: the view at 112 px, RGB + height above ground ((z - ground level) - depth, the cue
that separates a car from the asphalt) + pixel coordinates. The instruction conditions it token by
token:

    E        = HashedTextEncoder(instruction)                 (B, N, d)   mask (B, N)
    Q        = Attention(learned queries (K), E)              (B, K, d)   attention over the tokens
    colour   = sigmoid(Linear(Q_0..Q_{P-1}))                  (B, P, 3)   P colour prototypes read
    off the text S_p      = exp(-|rgb - colour_p|^2 / 2 sigma_p^2)         (B, P, H, W) per-pixel
    similarity maps FiLM     = Linear(Q) -> (gamma, beta) per conv layer       conditions every conv
    stage H        = conv stack([rgb, height, coords, S]) + FiLM     (B, 1, 56, 56) logits: "the
    target is here"

Everything (word vectors, queries, prototypes, convs) is learned end to end from near-target walks
(`train.near_target_walk`) with cross-entropy on the target's cell, 90-degree rotation augmentation.
`heading_of(logits)` turns the heatmap into the fine stage's command: the turn towards the best
cell.
`ViewPathFeatures` summarises the heatmap for a transformer (expected offset, peak, spread): the
token HETT's fine stage reads when `HettConfig.view_path` is on.

    python scripts/probe_fine_heading.py --encoder viewpath     # train and probe on unseen maps
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hett_uav.errors import HettError
from hett_uav.policy.text import HashedTextEncoder, Vocabulary

HEIGHT_SCALE_M = 10.0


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
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ViewPathError(f"unknown view path config fields {unknown}")
        return cls(**d)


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


class _FiLMConv(nn.Module):
    def __init__(self, c_in: int, c_out: int, dilation: int = 1, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride, padding=dilation, dilation=dilation)
        self.norm = nn.GroupNorm(4, c_out)

    def forward(self, x, gamma, beta):
        x = self.norm(self.conv(x))
        return F.relu(x * (1.0 + gamma[..., None, None]) + beta[..., None, None])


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
        self.layers = nn.ModuleList(
            [
                _FiLMConv(4 + 2 + c.prototypes, ch),
                _FiLMConv(ch, ch, stride=2),
                _FiLMConv(ch, ch),
                _FiLMConv(ch, ch, dilation=2),
                _FiLMConv(ch, ch, dilation=4),
            ]
        )
        self.film = nn.Linear(c.queries * c.text_dim, 2 * ch * len(self.layers))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.out = nn.Conv2d(ch, 1, 1)
        yy, xx = torch.meshgrid(
            torch.linspace(-1, 1, c.image_px), torch.linspace(-1, 1, c.image_px), indexing="ij"
        )
        self.register_buffer("coords", torch.stack([yy, xx])[None], persistent=False)

    def tokenize(self, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        return self.text.tokenize(list(instructions))

    def attend(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q (B, K, d): the K queries' attention over the tokens, weights (B, K, N))."""
        e, mask = self.text(tokens)
        scores = torch.einsum("kd,bnd->bkn", self.queries, self.key(e)) / math.sqrt(e.shape[-1])
        scores = scores.masked_fill(~mask[:, None, :], -1e4)
        w = scores.softmax(-1)
        return torch.einsum("bkn,bnd->bkd", w, self.value(e)), w

    def forward(self, view: torch.Tensor, tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        c = self.config
        q, _ = self.attend(tokens)
        b = view.shape[0]
        x = view.float()
        pr = self.proto(q[:, : c.prototypes])  # (B, P, 4)
        colour = torch.sigmoid(pr[..., :3])
        inv_var = torch.exp(
            -2.0 * (pr[..., 3] - 2.0)
        )  # sigma starts near e^-2 ~ 0.14 (36 RGB units)
        diff = x[:, None, :3] - colour[..., None, None]  # (B, P, 3, S, S)
        sim = torch.exp(-0.5 * (diff**2).sum(2) * inv_var[..., None, None])  # (B, P, S, S)
        h = torch.cat([x, self.coords.expand(b, -1, -1, -1), sim], 1)
        film = self.film(q.flatten(1)).view(b, len(self.layers), 2, -1)
        for k, layer in enumerate(self.layers):
            h = layer(h, film[:, k, 0], film[:, k, 1])
        return self.out(h).flatten(1)  # (B, G*G)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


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
    probability and entropy, through an MLP (what HETT's fine stage reads when view_path is on)."""

    N_SUMMARY = 6

    def __init__(self, grid: int, d_model: int):
        super().__init__()
        fwd, left = cell_offsets(grid)
        self.register_buffer("fwd", fwd, persistent=False)
        self.register_buffer("left", left, persistent=False)
        self.mlp = nn.Sequential(
            nn.Linear(self.N_SUMMARY, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )

    def summary(self, logits: torch.Tensor) -> torch.Tensor:
        p = logits.softmax(-1)
        i = p.argmax(-1)
        ent = -(p * torch.log(p + 1e-9)).sum(-1) / math.log(p.shape[-1])
        return torch.stack(
            [
                (p * self.fwd).sum(-1),
                (p * self.left).sum(-1),
                self.fwd[i],
                self.left[i],
                p.max(-1).values,
                ent,
            ],
            -1,
        )

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.summary(logits))


# -------------------------------------------------------------------------------------------------
# data and training (near-target walks)


@dataclass
class WalkViews:
    """Rendered walk states: views (V, S, S, 4) float16, task index, label turn (rad), cell,
    distance (m)."""

    views: np.ndarray
    task: np.ndarray
    turn_rad: np.ndarray
    cell: np.ndarray
    dist_m: np.ndarray


def render_walks(
    world,
    tasks,
    n_walks: int,
    rng: np.random.Generator,
    config: ViewPathConfig,
    states: int = 8,
    pick_random: bool = True,
) -> WalkViews:
    """n_walks near-target walks (`train.near_target_walk`) over `tasks`, every state rendered and
    labelled with the turn to face the target and its heatmap cell. pick_random False: walk k uses
    tasks[k]."""
    from hett_uav.citynav.geo import wrap_pi
    from hett_uav.policy.train import near_target_walk

    views, task_ids, turns, cells, dists = [], [], [], [], []
    for k in range(n_walks):
        ti = int(rng.integers(len(tasks))) if pick_random else k % len(tasks)
        t = tasks[ti]
        r = world.renderer(t.map_name)
        tx, ty = t.target_xy
        for x, y, z, yaw in near_target_walk(t, rng, n_states=states):
            obs = r.render(x, y, z, yaw)
            half = max(z - t.ground_level_m, 1.0)
            views.append(view_input(obs.rgb, obs.depth_m, half, config.image_px))
            turn = wrap_pi(math.atan2(ty - y, tx - x) - yaw)
            dist = math.hypot(tx - x, ty - y)
            turns.append(turn)
            cells.append(
                target_cell(dist * math.cos(turn), dist * math.sin(turn), half, config.grid)
            )
            task_ids.append(ti)
            dists.append(dist)
    return WalkViews(
        np.stack(views),
        np.asarray(task_ids),
        np.asarray(turns, np.float32),
        np.asarray(cells, np.int64),
        np.asarray(dists, np.float32),
    )


def _batch_tokens(
    net: ViewPath, instructions: Sequence[str], task_ids: np.ndarray
) -> dict[str, torch.Tensor]:
    return net.tokenize([instructions[int(i)] for i in task_ids])


def heading_errors_deg(
    net: ViewPath, data: WalkViews, instructions: Sequence[str], batch: int = 128
) -> np.ndarray:
    """Per-state |turn error| (degrees) of the heatmap's heading against the bearing to the
    target."""
    was = net.training
    net.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, len(data.views), batch):
            v = torch.from_numpy(data.views[lo : lo + batch]).permute(0, 3, 1, 2)
            logits = net(v, _batch_tokens(net, instructions, data.task[lo : lo + batch]))
            e = heading_of(logits, net.config.grid) - torch.from_numpy(
                data.turn_rad[lo : lo + batch]
            )
            out.append(torch.rad2deg(torch.atan2(torch.sin(e), torch.cos(e)).abs()).numpy())
    net.train(was)
    return np.concatenate(out)


def train_steps(
    net: ViewPath,
    opt: torch.optim.Optimizer,
    data: WalkViews,
    instructions: Sequence[str],
    n_steps: int,
    batch: int,
    gen: torch.Generator,
) -> list[float]:
    """n_steps of cross-entropy on the target's cell (states whose target is out of view are
    skipped), each batch rotated by a random multiple of 90 degrees."""
    net.train()
    g = net.config.grid
    losses = []
    cells_all = torch.from_numpy(data.cell)
    valid = torch.nonzero(cells_all >= 0).flatten()
    for _ in range(n_steps):
        idx = valid[torch.randint(0, len(valid), (batch,), generator=gen)]
        v = torch.from_numpy(data.views[idx.numpy()]).permute(0, 3, 1, 2).float()
        v, cells = rotate90(v, cells_all[idx], int(torch.randint(0, 4, (1,), generator=gen)), g)
        logits = net(v, _batch_tokens(net, instructions, data.task[idx.numpy()]))
        loss = F.cross_entropy(logits, cells)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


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
    return net.eval()


def elapsed(t0: float) -> str:
    return f"{time.perf_counter() - t0:.0f} s"
