"""The HETT network (Hierarchical Embodied Two-stage Transformer), readable top to bottom.

Shapes: B batch, T time steps, N instruction tokens, D model width, C visual channels, S history grid
side (S*S cells), S_L landmark map side. Positions are unit coordinates (u, v) of the 410 m navigation
frame (see `hett_uav.citynav.navmap`).

    E   = TextProj(TextEncoder(instruction))            (B, N, D)   with padding mask (B, N)
    L   = MLP(CNN(landmark map))                         (B, D)      filled polygons of named landmarks
    O_t = Darknet53(RGB-D view)                          (B, C, 7, 7)
    V_t = Attention(query from E, keys/values O_t)       (B, D)      instruction-aware visual feature
    P_t = MLP(u, v, (z - ground)/100, sin yaw, cos yaw)  (B, D)
    F_t = HistoryGrid({(V_k, p_k)}_{k<=t}, E)            (B, S*S, D) with cell mask (empty cells masked)
    coarse: MLT([q_goal; E; L; F_t])           -> G_t -> g_t = sigmoid(MLP(G_t)) in [0, 1]^2
    fine:   MLT([q_prog; q_head; E; L; F_t; V_t; P_t]) -> R_t, A_t
            r_t = sigmoid(MLP(R_t)),  a_t = atan2(tanh(MLP(A_t)))

With `view_path` on (off in the shipped default), the fine stage also reads the view path's grounding:
    H_t = ViewPath(view at 112 px + height above ground, instruction tokens)   (B, 56*56) "the target is here"
    h_t = MLP(summary(H_t))                              (B, D)      expected and peak offset, their direction,
                                                                     peak probability, entropy
    fine:   MLT([q_prog; q_head; E; L; F_t; V_t; P_t; h_t]) -> R_t, A_t
so the commanded turn and the progress (stop) readouts attend to where the heatmap puts the target. The view
path (`policy.viewpath`) uses HETT's vocabulary; its tokens ride in the batch's tokens under "vp_" keys
(`HettModel.tokenize`).

With `view_encoder="viewpath"` (needs `view_path`) the view path is HETT's only view encoder: no Darknet is built,
and O_t is the view path's last, instruction-conditioned feature map average-pooled to 7 x 7:
    (X_t, H_t) = ViewPath(view, instruction tokens)      X_t (B, c, 56, 56)
    O_t = AvgPool_8(X_t)                                 (B, c, 7, 7)
so one 0.1 GFLOP network gives both the visual tokens (V_t, the history grid's features) and the heatmap.

Choices the paper leaves open, made here:
* The readouts G_t, R_t, A_t are learned query tokens prepended to the sequence (as BERT's [CLS]).
* g_t uses a sigmoid per coordinate: the paper writes Softmax, but a softmax over two numbers makes
  them sum to 1 and cannot express a point anywhere in [0, 1]^2.
* a_t is the turn relative to the current yaw, CCW positive (yaw convention), the label being
  (sin, cos) of wrap(bearing_to_goal - yaw); the tanh pair is ordered (sin, cos), a_t = atan2(sin, cos).
* Historical grid: K = Softmax_j(M E^T / sqrt(D)) in [0,1]^{J x N} (softmax over the J features of the
  cell, per instruction token), and the scalar weight of feature j is its mean over the non-padding
  tokens, k_j = mean_n K_{jn}. Each column of K sums to 1, so the k_j do too and the cell token
  sum_j k_j m_j is a convex combination of the cell's features. Empty cells are masked out of
  attention. A position outside the frame counts in the nearest border cell. History at step t
  includes step t itself (M_t = M_{t-1} U [V_t, p_t]).
* The coarse and fine stages are two transformer stacks with separate weights (they read different
  token sets). `two_stage=False` is the ablation with one stack over all tokens predicting all three
  outputs (the policy then flies to its goal every step, no refinement stage). `history_grid=0` drops the F_t tokens.
* Losses are MSE, averaged over valid steps: 2.0 goal + 1.5 heading (on the tanh pair vs (sin, cos))
  + 0.1 progress (label clip(1 - dist / 100 m, 0, 1)).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from hett_uav.citynav.navmap import ALT_SCALE_M
from hett_uav.errors import HettError
from hett_uav.io import config_from_dict
from hett_uav.policy.darknet import FULL_DEPTH, Darknet53
from hett_uav.policy.text import Vocabulary, build_text_encoder
from hett_uav.policy.viewpath import (
    ViewPath,
    ViewPathConfig,
    ViewPathError,
    ViewPathFeatures,
    exact_shortcuts,
    hett_view_input,
    in_view_chunks,
)

IMAGE_PX = 224
VISUAL_GRID = 7  # O_t is VISUAL_GRID x VISUAL_GRID cells
DEPTH_SCALE_M = 200.0
POSE_FEATURES = 5


class ConfigError(HettError):
    """A HettConfig with a missing, unknown or out-of-range field."""


#: Sizes a config may ask for: far above any model this project trains, far below what would make building
#: the network exhaust memory (a sidecar with max_tokens 10^12 must be an error, not an allocation).
CONFIG_LIMITS: dict[str, tuple[float, float]] = {
    "text_dim": (1, 8192), "text_buckets": (1, 1 << 22), "max_tokens": (1, 4096), "d_model": (1, 8192),
    "n_head": (1, 256), "n_layer": (1, 128), "mlp_ratio": (1, 64), "dropout": (0.0, 0.99),
    "landmark_px": (16, 2048), "darknet_width": (0.01, 8.0), "darknet_depth": (0, 64),
    "visual_channels": (1, 8192), "history_grid": (0, 16),
}


@dataclass
class HettConfig:
    """Architecture and loss weights. Defaults are the CPU model; `HettConfig.paper()` the full one."""

    # text
    text_encoder: str = "hashed"  # "hashed" (offline) or "bert" (local folder, needs transformers)
    text_model_path: str = ""
    text_dim: int = 128  # d; the hashed encoder's width (a BERT sets its own)
    text_buckets: int = 16384
    max_tokens: int = 96  # words + punctuation; longer instructions are cut
    # transformer
    d_model: int = 128  # D
    n_head: int = 4
    n_layer: int = 2  # per stage
    mlp_ratio: int = 4
    dropout: float = 0.0
    # landmark map
    landmark_px: int = 128  # S_L
    # view
    darknet_width: float = 0.25
    darknet_depth: tuple[int, ...] = (1, 1, 2, 2, 1)
    visual_channels: int = 128  # C (the Darknet's; with view_encoder "viewpath" the view path's channels)
    view_encoder: str = "darknet"  # "darknet" or "viewpath": the view path's pooled feature map is O_t
    # history and ablations
    history_grid: int = 5  # S in {0, 3, 5, 7}; 0 = no history tokens
    two_stage: bool = True
    # the view path's heatmap as a fine-stage token (`policy.viewpath`); its ViewPathConfig fields
    view_path: bool = False
    view_path_config: dict = field(default_factory=dict)
    # loss weights
    goal_weight: float = 2.0
    heading_weight: float = 1.5
    progress_weight: float = 0.1

    def __post_init__(self) -> None:
        self.darknet_depth = tuple(int(d) for d in self.darknet_depth)
        for name, (lo, hi) in CONFIG_LIMITS.items():
            v = getattr(self, name)
            values = v if isinstance(v, tuple) else (v,)
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and lo <= x <= hi for x in values):
                raise ConfigError(f"{name} = {v!r} is out of range (allowed {lo:g}..{hi:g})")
        if self.text_encoder not in ("hashed", "bert"):
            raise ConfigError(f"text_encoder must be 'hashed' or 'bert', got {self.text_encoder!r}")
        if self.d_model % self.n_head:
            raise ConfigError(f"d_model {self.d_model} must be divisible by n_head {self.n_head}")
        if self.history_grid < 0 or self.history_grid > 16:
            raise ConfigError(f"history_grid must be 0 (off) or a grid side up to 16, got {self.history_grid}")
        if len(self.darknet_depth) != 5:
            raise ConfigError(f"darknet_depth must have 5 stage block counts, got {self.darknet_depth}")
        if self.landmark_px < 16:
            raise ConfigError(f"landmark_px must be at least 16, got {self.landmark_px}")
        for name in ("text_dim", "text_buckets", "max_tokens", "n_layer", "visual_channels", "mlp_ratio"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if not isinstance(self.view_path, bool):
            raise ConfigError(f"view_path must be true or false, got {self.view_path!r}")
        try:
            ViewPathConfig.from_dict(self.view_path_config)
        except (ViewPathError, TypeError, AttributeError) as e:
            raise ConfigError(f"bad view_path_config {self.view_path_config!r}: {e}") from e
        if self.view_encoder not in ("darknet", "viewpath"):
            raise ConfigError(f"view_encoder must be 'darknet' or 'viewpath', got {self.view_encoder!r}")
        if self.view_encoder == "viewpath" and not self.view_path:
            raise ConfigError("view_encoder 'viewpath' needs view_path true (the view path is the encoder)")
        if self.view_path and self.text_encoder != "hashed":
            raise ConfigError("view_path needs text_encoder='hashed' (the view path embeds HETT's vocabulary)")

    @classmethod
    def paper(cls, **overrides: Any) -> HettConfig:
        """Full Darknet-53 (41 M parameters, 512 x 7 x 7) and a wider transformer, for GPUs."""
        base = dict(darknet_width=1.0, darknet_depth=FULL_DEPTH, visual_channels=512, d_model=256,
                    n_head=8, n_layer=4, text_dim=256, landmark_px=240)
        return cls(**{**base, **overrides})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["darknet_depth"] = list(self.darknet_depth)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> HettConfig:
        try:
            return config_from_dict(cls, d, ConfigError, "config")
        except TypeError as e:
            raise ConfigError(f"bad config: {e}") from e


# ---------------------------------------------------------------------------------------------------
# inputs


def preprocess_view(rgb: torch.Tensor, depth_m: torch.Tensor) -> torch.Tensor:
    """rgb (B, 224, 224, 3) uint8 + depth_m (B, 256, 256) float -> (B, 4, 224, 224) float32.

    RGB / 255; depth resized to 224 (bilinear, as an image) and divided by 200 m.
    """
    x = rgb.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, 224, 224)
    d = depth_m.float().unsqueeze(1)  # (B, 1, 256, 256)
    if d.shape[-2:] != x.shape[-2:]:
        d = F.interpolate(d, size=x.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat([x, d / DEPTH_SCALE_M], 1)


@dataclass
class HettBatch:
    """A batch of episode prefixes for training: T steps each, padded (step_mask False on padding).

    tokens:       from `model.text.tokenize(instructions)` (B rows)
    landmark_map: (B, 1, S_L, S_L) float, `NavFrame.landmark_map`
    view:         (B, T, 4, 224, 224) float, `preprocess_view`; None when view_features are given
    pose:         (B, T, 5) float, `NavFrame.pose_features` (the first two are (u, v))
    step_mask:    (B, T) bool
    view_features: (B, T, C, 7, 7) float, the views already through `HettModel.encode_visual` (a frozen
                  encoder's cached feature maps); the view encoder is then not run
    view_heatmap: (B, T, G*G) float, the view path's logits already computed (a frozen view path's cache);
                  with view_path on and view None it must be given
    """

    tokens: dict[str, torch.Tensor]
    landmark_map: torch.Tensor
    view: torch.Tensor | None
    pose: torch.Tensor
    step_mask: torch.Tensor
    view_features: torch.Tensor | None = None
    view_heatmap: torch.Tensor | None = None


def make_batch(model: HettModel, instructions, landmark_maps, rgb, depth_m, pose, step_mask) -> HettBatch:
    """Collate numpy episode prefixes into a HettBatch on the model's device.

    instructions: B strings; landmark_maps (B, S_L, S_L) float (`NavFrame.landmark_map`);
    rgb (B, T, 224, 224, 3) uint8; depth_m (B, T, 256, 256) float; pose (B, T, 5) (`NavFrame.pose_features`);
    step_mask (B, T) bool, False on padded steps (their images may be zeros).
    """
    dev = next(model.parameters()).device
    rgb_t, depth_t = torch.as_tensor(rgb), torch.as_tensor(depth_m)
    b, t = rgb_t.shape[:2]
    view = preprocess_view(rgb_t.reshape(b * t, *rgb_t.shape[2:]).to(dev),
                           depth_t.reshape(b * t, *depth_t.shape[2:]).to(dev)).view(b, t, 4, *rgb_t.shape[2:4])
    tokens = {k: v.to(dev) for k, v in model.tokenize(list(instructions)).items()}
    lm = torch.as_tensor(landmark_maps, dtype=torch.float32).unsqueeze(1).to(dev)
    return HettBatch(tokens, lm, view, torch.as_tensor(pose, dtype=torch.float32).to(dev),
                     torch.as_tensor(step_mask, dtype=torch.bool).to(dev))


@dataclass
class HettTargets:
    """Labels per step: goal (B, T, 2) unit coords, heading (B, T, 2) = (sin, cos) of the relative
    heading to the goal, progress (B, T) = clip(1 - dist_xy / 100 m, 0, 1)."""

    goal: torch.Tensor
    heading: torch.Tensor
    progress: torch.Tensor


@dataclass
class HettOutput:
    """Predictions (B, T, ...) or (B, ...) and, given targets, the weighted loss and its terms."""

    goal: torch.Tensor  # (..., 2) in [0, 1]^2, unit coords (u, v)
    heading_vec: torch.Tensor  # (..., 2) tanh pair (sin, cos)
    turn_rad: torch.Tensor  # (...) a_t = atan2(sin, cos) in (-pi, pi]
    progress: torch.Tensor  # (...) r_t in [0, 1]
    loss: torch.Tensor | None = None
    loss_terms: dict[str, torch.Tensor] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------
# modules

# Rows a matrix product gets at least (`Block.forward_rows`): measured on torch 2.13's CPU build at one thread, a
# Linear over 1 to 3 rows rounds differently from the same rows inside a larger one.
MIN_GEMM_ROWS = 4


class Block(nn.Module):
    """Pre-LN transformer block with masked multi-head self-attention."""

    def __init__(self, d: int, n_head: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, mlp_ratio * d), nn.GELU(), nn.Linear(mlp_ratio * d, d))
        self.drop = nn.Dropout(dropout)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape  # x (B, T, D), mask (B, T) True = real token
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=2)
        q, k, v = (z.view(b, t, self.n_head, d // self.n_head).transpose(1, 2) for z in (q, k, v))  # (B, h, T, hd)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask[:, None, None, :], dropout_p=self.dropout if self.training else 0.0
        )  # (B, h, T, hd)
        x = x + self.drop(self.proj(y.transpose(1, 2).reshape(b, t, d)))
        return x + self.drop(self.mlp(self.ln2(x)))

    def forward_rows(self, x: torch.Tensor, mask: torch.Tensor, rows: int) -> torch.Tensor:
        """`forward(x, mask)[:, :rows]` without the projection and MLP of the other rows (the last block at
        inference: nothing reads them), bit for bit the same at one thread: the attention still runs over every
        row (a shorter query block rounds differently), and at least MIN_GEMM_ROWS rows go through each matrix
        product (fewer take another BLAS path, which rounds differently too)."""
        b, t, d = x.shape
        n = min(t, max(rows, -(-MIN_GEMM_ROWS // b)))
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=2)
        q, k, v = (z.view(b, t, self.n_head, d // self.n_head).transpose(1, 2) for z in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])[:, :, :n]  # (B, h, n, hd)
        x = x[:, :n] + self.proj(y.transpose(1, 2).reshape(b, n, d))
        return (x + self.mlp(self.ln2(x)))[:, :rows]


class Transformer(nn.Module):
    """The multi-layer transformer (MLT): n_layer blocks + final LayerNorm; (B, T, D) -> (B, T, D)."""

    def __init__(self, cfg: HettConfig):
        super().__init__()
        self.blocks = nn.ModuleList(Block(cfg.d_model, cfg.n_head, cfg.mlp_ratio, cfg.dropout)
                                    for _ in range(cfg.n_layer))
        self.ln = nn.LayerNorm(cfg.d_model)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, rows: int | None = None) -> torch.Tensor:
        """All T outputs, or with `rows` only the first `rows` (B, rows, D): the query tokens a decision reads
        (the last block over those rows only when `exact_shortcuts`)."""
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            if i == last and rows is not None and not blk.training and exact_shortcuts():
                return self.ln(blk.forward_rows(x, mask, rows))
            x = blk(x, mask)
        return self.ln(x) if rows is None else self.ln(x)[:, :rows]  # autograd's graph as it always was


class LandmarkEncoder(nn.Module):
    """L = MLP(CNN(M^L)): (B, 1, S_L, S_L) -> (B, D). Pools to 4 x 4 to keep where the landmarks are."""

    def __init__(self, d: int):
        super().__init__()
        chans = [1, 16, 32, 64, 64]
        layers: list[nn.Module] = []
        for c_in, c_out in pairwise(chans):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(4))  # (B, 64, 4, 4)
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(64 * 16, d), nn.GELU(), nn.Linear(d, d))

    def forward(self, m: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.cnn(m))  # (B, D)


class InstructionVisualAttention(nn.Module):
    """V_t = Attention([E; O_t]): a query from the instruction attends over the 7 x 7 visual tokens.

    query = q0 + W mean_valid(E)  (B, 1, D);  keys/values = W_o O_t + pos  (B, 49, D);  then an MLP.
    """

    def __init__(self, c: int, d: int, n_head: int, grid_cells: int = 49):
        super().__init__()
        self.n_head = n_head
        self.vis = nn.Linear(c, d)
        self.pos = nn.Parameter(torch.zeros(1, grid_cells, d))
        self.q0 = nn.Parameter(torch.zeros(1, 1, d))
        self.text_q = nn.Linear(d, d)
        self.ln_kv = nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.proj = nn.Linear(d, d)
        self.ln = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        nn.init.normal_(self.pos, std=0.02)

    def _query_keys_values(self, o: torch.Tensor, e: torch.Tensor, e_mask: torch.Tensor):
        """(query (B, 1, D), q (B, h, 1, hd), k, v (B, h, 49, hd)) for o (B, C, 7, 7), e (B, N, D),
        e_mask (B, N)."""
        b, c, h, w = o.shape
        tokens = self.vis(o.flatten(2).transpose(1, 2))  # (B, 49, D)
        if tokens.shape[1] != self.pos.shape[1]:
            raise ValueError(f"visual feature map {h}x{w} does not match the {self.pos.shape[1]} position embeddings")
        kv = self.ln_kv(tokens + self.pos)
        m = e_mask.unsqueeze(-1).to(e.dtype)  # (B, N, 1)
        e_mean = (e * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp(min=1.0)  # (B, 1, D)
        query = self.q0 + self.text_q(e_mean)  # (B, 1, D)
        d = query.shape[-1]
        hd = d // self.n_head
        q = self.q(query).view(b, 1, self.n_head, hd).transpose(1, 2)  # (B, h, 1, hd)
        k, v = (z.view(b, h * w, self.n_head, hd).transpose(1, 2) for z in self.kv(kv).split(d, dim=2))
        return query, q, k, v

    def forward(self, o: torch.Tensor, e: torch.Tensor, e_mask: torch.Tensor) -> torch.Tensor:
        query, q, k, v = self._query_keys_values(o, e, e_mask)
        b, d = query.shape[0], query.shape[-1]
        y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, 1, d)  # (B, 1, D)
        x = query + self.proj(y)
        return (x + self.mlp(self.ln(x))).squeeze(1)  # (B, D)

    def attention_weights(self, o: torch.Tensor, e: torch.Tensor, e_mask: torch.Tensor) -> torch.Tensor:
        """(B, h, w): the instruction query's attention weights over the view's cells, averaged over the
        heads (each map sums to 1): the weights `forward` attends with."""
        _, q, k, _ = self._query_keys_values(o, e, e_mask)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)  # (B, heads, 1, hw)
        return att.mean(1).view(o.shape[0], o.shape[2], o.shape[3])


def grid_cell_ids(uv: torch.Tensor, s: int) -> torch.Tensor:
    """(..., 2) unit coords (u, v) -> (...) cell index row * S + col, outside points in the border cell."""
    col = (uv[..., 0] * s).floor().clamp(0, s - 1).long()
    row = (uv[..., 1] * s).floor().clamp(0, s - 1).long()
    return row * s + col


def grid_aggregate(
    m: torch.Tensor, cell: torch.Tensor, m_mask: torch.Tensor, e: torch.Tensor, e_mask: torch.Tensor, n_cells: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Historical grid tokens F (B, n_cells, D) and cell mask (B, n_cells) (True = non-empty cell).

    m (B, T, D) stored features, cell (B, T) their cell ids, m_mask (B, T) which are stored,
    e (B, N, D) instruction embeddings, e_mask (B, N). Per cell: K = softmax over the cell's features
    of m e^T / sqrt(D) (J x N), k_j = mean over valid tokens of K_j., token = sum_j k_j m_j.
    """
    d = m.shape[-1]
    logits = torch.einsum("btd,bnd->btn", m, e) / math.sqrt(d)  # (B, T, N)
    cells = torch.arange(n_cells, device=m.device)
    member = (cell.unsqueeze(1) == cells[None, :, None]) & m_mask.unsqueeze(1)  # (B, cells, T)
    scores = logits.unsqueeze(1).masked_fill(~member.unsqueeze(-1), float("-inf"))  # (B, cells, T, N)
    k = torch.softmax(scores, dim=2)  # softmax over the cell's features j; NaN on empty cells
    k = torch.where(member.unsqueeze(-1), k, torch.zeros((), dtype=k.dtype, device=k.device))
    valid = e_mask.to(k.dtype)[:, None, None, :]  # (B, 1, 1, N)
    k_j = (k * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)  # (B, cells, T)
    return torch.einsum("bct,btd->bcd", k_j, m), member.any(-1)  # (B, cells, D), (B, cells)


class HistoryGrid(nn.Module):
    """F_t: an S x S grid over the navigation frame; cell tokens = Linear(grid_aggregate) + cell position."""

    def __init__(self, s: int, d: int):
        super().__init__()
        self.s = s
        self.proj = nn.Linear(d, d)
        self.cell_pos = nn.Parameter(torch.zeros(1, s * s, d))
        nn.init.normal_(self.cell_pos, std=0.02)

    def forward(self, m, uv, m_mask, e, e_mask) -> tuple[torch.Tensor, torch.Tensor]:
        # m (B, T, D), uv (B, T, 2), m_mask (B, T), e (B, N, D), e_mask (B, N)
        f, cell_mask = grid_aggregate(m, grid_cell_ids(uv, self.s), m_mask, e, e_mask, self.s * self.s)
        return self.proj(f) + self.cell_pos, cell_mask  # (B, S*S, D), (B, S*S)


def _head(d: int, out: int) -> nn.Module:
    return nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, out))


# token types
QUERY, TEXT, LANDMARK, HISTORY, VIEW, POSE = range(6)


class HettModel(nn.Module):
    """The HETT network. `forward(batch, targets)` for training; `encode_*` + `decide` for step-wise use."""

    def __init__(self, config: HettConfig, vocab: Vocabulary | None = None):
        super().__init__()
        cfg = self.config = config
        d = cfg.d_model
        self.text = build_text_encoder(cfg.text_encoder, vocab, cfg.text_dim, cfg.text_buckets, cfg.max_tokens,
                                       cfg.text_model_path)
        self.text_proj = nn.Linear(self.text.dim, d)
        self.text_pos = nn.Parameter(torch.zeros(1, cfg.max_tokens, d))
        self.type_emb = nn.Embedding(6, d)
        self.landmark = LandmarkEncoder(d)
        self.viewpath: ViewPath | None = None
        self.darknet: Darknet53 | None = None
        vis_channels = cfg.visual_channels
        if cfg.view_path:
            vp_cfg = ViewPathConfig.from_dict(cfg.view_path_config)
            self.viewpath = ViewPath(vp_cfg, vocab)
            self.heatmap_token = ViewPathFeatures(vp_cfg.grid, d)
            self.heatmap_type = nn.Parameter(torch.zeros(d))  # its token type (type_emb keeps its 6 rows)
            if cfg.view_encoder == "viewpath":
                if vp_cfg.grid % VISUAL_GRID:
                    raise ConfigError(f"view path grid {vp_cfg.grid} must be a multiple of {VISUAL_GRID}")
                vis_channels = vp_cfg.channels
        if cfg.view_encoder == "darknet":
            self.darknet = Darknet53(4, cfg.darknet_width, cfg.darknet_depth, cfg.visual_channels)
        self.view_attn = InstructionVisualAttention(vis_channels, d, cfg.n_head)
        self.pose = nn.Sequential(nn.Linear(POSE_FEATURES, d), nn.GELU(), nn.Linear(d, d))
        self.history = HistoryGrid(cfg.history_grid, d) if cfg.history_grid > 0 else None
        self.queries = nn.Parameter(torch.zeros(1, 3, d))  # goal, progress, heading readouts
        self.coarse = Transformer(cfg) if cfg.two_stage else None
        self.fine = Transformer(cfg)
        self.goal_head = _head(d, 2)
        self.progress_head = _head(d, 1)
        self.heading_head = _head(d, 2)
        nn.init.normal_(self.text_pos, std=0.02)
        nn.init.normal_(self.queries, std=0.02)

    # -- encoders -----------------------------------------------------------------------------------

    def tokenize(self, instructions) -> dict[str, torch.Tensor]:
        """The text encoder's tokens, plus the view path's under "vp_" keys when view_path is on."""
        tokens = self.text.tokenize(list(instructions))
        if self.viewpath is not None:
            tokens.update({f"vp_{k}": v for k, v in self.viewpath.tokenize(list(instructions)).items()})
        return tokens

    def view_path_tokens(self, tokens: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if not any(k.startswith("vp_") for k in tokens):
            raise ValueError("view_path is on: tokenize instructions with HettModel.tokenize (no vp_ tokens)")
        return {k[3:]: v for k, v in tokens.items() if k.startswith("vp_")}

    def encode_heatmap(self, view: torch.Tensor, alt_agl_m: torch.Tensor, tokens: dict[str, torch.Tensor]
                       ) -> torch.Tensor:
        """The view path's logits (B, G*G) from preprocessed views (B, 4, 224, 224), the altitude above the
        ground (B,) and `tokenize` tokens (B rows)."""
        if self.viewpath is None:
            raise ValueError("encode_heatmap needs view_path on")
        x = hett_view_input(view, alt_agl_m, self.viewpath.config.image_px)
        return self.viewpath(x, self.view_path_tokens(tokens))

    def encode_heatmap_token(self, logits: torch.Tensor) -> torch.Tensor:
        """h_t (B, D): the fine stage's token for heatmap logits (B, G*G)."""
        return self.heatmap_token(logits.float())

    def encode_instruction(self, tokens: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """E (B, N, D) and its mask (B, N); padding rows are zero."""
        e, mask = self.text(tokens)  # (B, N, d)
        n = e.shape[1]
        if n > self.config.max_tokens:
            raise ValueError(f"{n} instruction tokens exceed max_tokens={self.config.max_tokens}")
        e = self.text_proj(e) + self.text_pos[:, :n]  # (B, N, D)
        return e * mask.unsqueeze(-1).to(e.dtype), mask

    def encode_landmarks(self, landmark_map: torch.Tensor) -> torch.Tensor:
        return self.landmark(landmark_map)  # (B, 1, S_L, S_L) -> (B, D)

    def encode_views(self, view: torch.Tensor) -> torch.Tensor:
        """The Darknet feature maps of preprocessed views: (B, 4, 224, 224) -> (B, C, 7, 7)."""
        if self.darknet is None:
            raise ValueError("view_encoder is 'viewpath': encode views with encode_visual (it needs the tokens)")
        return self.darknet(view)

    def encode_visual(self, view: torch.Tensor, alt_agl_m: torch.Tensor, tokens: dict[str, torch.Tensor],
                      darknet: nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(O_t (B, C, 7, 7), the view path's logits (B, G*G) or None without it) of preprocessed views
        (B, 4, 224, 224) at altitudes above the ground (B,), for `tokenize` tokens (B rows). Runs the view
        encoder once; `darknet` stands in for the model's own (a fused copy, `policy.inference`)."""
        if self.config.view_encoder == "viewpath":
            vp, px = self.viewpath, self.viewpath.config.image_px
            feats = in_view_chunks(lambda v, a, *cond: vp.pixels(hett_view_input(v, a, px), *cond),
                                   view, alt_agl_m, *vp.condition(self.view_path_tokens(tokens)))
            return F.adaptive_avg_pool2d(feats, VISUAL_GRID), vp.out(feats).flatten(1)
        o = (darknet or self.darknet)(view)
        logits = self.encode_heatmap(view, alt_agl_m, tokens) if self.viewpath is not None else None
        return o, logits

    def encode_view(self, view: torch.Tensor | None, e: torch.Tensor, e_mask: torch.Tensor,
                    features: torch.Tensor | None = None) -> torch.Tensor:
        """V_t (B, D): the instruction-aware attention over the view's feature maps, computed from the view
        or given as `features` (B, C, 7, 7) from `encode_views`."""
        o = self.encode_views(view) if features is None else features
        return self.view_attn(o, e, e_mask)  # (B, D)

    def encode_pose(self, pose: torch.Tensor) -> torch.Tensor:
        return self.pose(pose)  # (B, 5) -> (B, D)

    def history_tokens(self, m, uv, m_mask, e, e_mask) -> tuple[torch.Tensor, torch.Tensor]:
        """F_t (B, S*S, D) and cell mask from stored (V, uv) (B, T, ...); (B, 0, D) when history is off."""
        if self.history is None:
            b = m.shape[0]
            return m.new_zeros(b, 0, self.config.d_model), torch.zeros(b, 0, dtype=torch.bool, device=m.device)
        return self.history(m, uv, m_mask, e, e_mask)

    # -- the two stages -------------------------------------------------------------------------------

    def decide(self, e, e_mask, lmk, f, f_mask, v, p, h=None) -> HettOutput:
        """One decision per row. e (B, N, D), e_mask (B, N), lmk (B, D), f (B, S*S, D), f_mask (B, S*S),
        v (B, D), p (B, D), h (B, D) the heatmap token (view_path on; None: no such token)
        -> goal (B, 2), heading_vec (B, 2), turn_rad (B), progress (B)."""
        b = e.shape[0]
        te = self.type_emb.weight
        q = self.queries.expand(b, -1, -1) + te[QUERY]  # (B, 3, D)
        ctx = [e + te[TEXT], (lmk + te[LANDMARK]).unsqueeze(1), f + te[HISTORY]]  # coarse context
        ctx_mask = [e_mask, e_mask.new_ones(b, 1), f_mask]
        local_toks = [v + te[VIEW], p + te[POSE]]
        if h is not None:
            local_toks.append(h + self.heatmap_type)
        local = torch.stack(local_toks, 1)  # (B, 2 or 3, D)
        ones = e_mask.new_ones(b, 1)
        local_mask = e_mask.new_ones(b, local.shape[1])
        if self.coarse is not None:
            x = torch.cat([q[:, :1], *ctx], 1)  # (B, 1 + N + 1 + S*S, D)
            g_tok = self.coarse(x, torch.cat([ones, *ctx_mask], 1), rows=1)[:, 0]  # G_t (B, D)
            x = torch.cat([q[:, 1:], *ctx, local], 1)  # (B, 2 + N + 1 + S*S + 2|3, D)
            y = self.fine(x, torch.cat([ones, ones, *ctx_mask, local_mask], 1), rows=2)
            r_tok, a_tok = y[:, 0], y[:, 1]  # R_t, A_t (B, D)
        else:
            x = torch.cat([q, *ctx, local], 1)  # single stage (B, 3 + N + 1 + S*S + 2|3, D)
            y = self.fine(x, torch.cat([ones, ones, ones, *ctx_mask, local_mask], 1), rows=3)
            g_tok, r_tok, a_tok = y[:, 0], y[:, 1], y[:, 2]
        goal = torch.sigmoid(self.goal_head(g_tok))  # (B, 2)
        progress = torch.sigmoid(self.progress_head(r_tok)).squeeze(-1)  # (B,)
        hv = torch.tanh(self.heading_head(a_tok))  # (B, 2) = (sin, cos)
        return HettOutput(goal, hv, torch.atan2(hv[..., 0], hv[..., 1]), progress)

    # -- training forward -----------------------------------------------------------------------------

    def forward(self, batch: HettBatch, targets: HettTargets | None = None) -> HettOutput:
        """Predictions for every step of every episode prefix (B, T, ...), history causal in t."""
        pose, step_mask = batch.pose, batch.step_mask
        b, t = step_mask.shape
        e, e_mask = self.encode_instruction(batch.tokens)  # (B, N, D), (B, N)
        lmk = self.encode_landmarks(batch.landmark_map)  # (B, D)
        n = e.shape[1]
        e_bt = e.unsqueeze(1).expand(b, t, n, -1).reshape(b * t, n, -1)  # (B*T, N, D)
        em_bt = e_mask.unsqueeze(1).expand(b, t, n).reshape(b * t, n)
        logits = None
        if batch.view_features is not None:
            o = batch.view_features.reshape(b * t, *batch.view_features.shape[2:])
            if self.viewpath is not None and batch.view_heatmap is None:
                raise ValueError("view_path is on: cached view_features need their view_heatmap")
        elif batch.view is not None:
            vp_tok = {k: v_.repeat_interleave(t, 0) for k, v_ in batch.tokens.items() if k.startswith("vp_")}
            o, logits = self.encode_visual(batch.view.reshape(b * t, *batch.view.shape[2:]),
                                           pose[..., 2].reshape(b * t) * ALT_SCALE_M, vp_tok)
        else:
            raise ValueError("the batch needs view or view_features")
        if self.viewpath is not None and batch.view_heatmap is not None:  # cached logits win over the view's
            logits = batch.view_heatmap.reshape(b * t, -1)
        v = self.encode_view(None, e_bt, em_bt, o)  # (B*T, D)
        p = self.encode_pose(pose.reshape(b * t, -1))  # (B*T, D)
        causal = torch.tril(torch.ones(t, t, dtype=torch.bool, device=step_mask.device))  # (T, T)
        hist_mask = (causal.unsqueeze(0) & step_mask.unsqueeze(1)).reshape(b * t, t)  # (B*T, T') t' <= t
        m = v.view(b, 1, t, -1).expand(b, t, t, -1).reshape(b * t, t, -1)  # (B*T, T', D)
        uv = pose[..., :2].unsqueeze(1).expand(b, t, t, 2).reshape(b * t, t, 2)
        f, f_mask = self.history_tokens(m, uv, hist_mask, e_bt, em_bt)
        l_bt = lmk.unsqueeze(1).expand(b, t, -1).reshape(b * t, -1)
        h = self.encode_heatmap_token(logits) if logits is not None else None
        out = self.decide(e_bt, em_bt, l_bt, f, f_mask, v, p, h)
        out = HettOutput(out.goal.view(b, t, 2), out.heading_vec.view(b, t, 2), out.turn_rad.view(b, t),
                         out.progress.view(b, t))
        if targets is not None:
            out.loss, out.loss_terms = self.loss(out, targets, step_mask)
        return out

    def loss(self, out: HettOutput, tg: HettTargets, step_mask: torch.Tensor):
        """2.0 goal + 1.5 heading + 0.1 progress (config weights), each an MSE over valid steps."""
        w = step_mask.to(out.goal.dtype)  # (B, T)
        denom = w.sum().clamp(min=1.0)
        goal = tg.goal if tg.goal.dim() == 3 else tg.goal.unsqueeze(1).expand_as(out.goal)
        terms = {
            "goal": (((out.goal - goal) ** 2).mean(-1) * w).sum() / denom,
            "heading": (((out.heading_vec - tg.heading) ** 2).mean(-1) * w).sum() / denom,
            "progress": (((out.progress - tg.progress) ** 2) * w).sum() / denom,
        }
        c = self.config
        total = (c.goal_weight * terms["goal"] + c.heading_weight * terms["heading"]
                 + c.progress_weight * terms["progress"])
        return total, {k: v.detach() for k, v in terms.items()}

    # -- accounting -----------------------------------------------------------------------------------

    def num_params(self, exclude_darknet: bool = False) -> int:
        """Trainable + buffer-free parameter count (a frozen BERT is not counted: it is not stored)."""
        skip = {id(p) for p in self.darknet.parameters()} if exclude_darknet and self.darknet is not None else set()
        return sum(p.numel() for p in self.parameters() if id(p) not in skip)

    def estimate_flops(self, n_tokens: int = 32, history_steps: int = 10) -> dict[str, int]:
        """FLOPs (2 x multiply-adds) of one decision step, measured by hooks on a dummy input.

        Counts conv and linear layers plus attention matmuls; 'step' is what `Policy.step` runs
        (view encoder, pose, history grid, both stages), 'reset' the per-episode text + landmark encoders,
        'darknet' the Darknet backbone alone (0 when the view path is the view encoder).
        """
        counts = {"conv_linear": 0}

        def hook(mod, inp, out):
            if isinstance(mod, nn.Conv2d):
                k = mod.weight.shape[1] * mod.weight.shape[2] * mod.weight.shape[3]
                counts["conv_linear"] += 2 * out.numel() * k
            elif isinstance(mod, nn.Linear):
                counts["conv_linear"] += 2 * out.numel() * mod.in_features

        handles = [m.register_forward_hook(hook) for m in self.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
        cfg, d = self.config, self.config.d_model
        dev = next(self.parameters()).device
        try:
            was_training = self.training
            self.eval()
            with torch.no_grad():
                tokens = self.tokenize([" ".join(["word"] * n_tokens)])
                tokens = {k: v.to(dev) for k, v in tokens.items()}
                e, e_mask = self.encode_instruction(tokens)
                self.encode_landmarks(torch.zeros(1, 1, cfg.landmark_px, cfg.landmark_px, device=dev))
                reset = counts["conv_linear"]
                counts["conv_linear"] = 0
                view0 = torch.zeros(1, 4, IMAGE_PX, IMAGE_PX, device=dev)
                alt0 = torch.full((1,), 50.0, device=dev)
                darknet = 0
                if self.darknet is not None:
                    self.darknet(view0)
                    darknet = counts["conv_linear"]
                    counts["conv_linear"] = 0
                o, logits = self.encode_visual(view0, alt0, tokens)
                v = self.view_attn(o, e, e_mask)
                p = self.encode_pose(torch.zeros(1, POSE_FEATURES, device=dev))
                m = v.unsqueeze(1).expand(1, history_steps, d)
                uv = torch.rand(1, history_steps, 2, device=dev)
                steps = torch.ones(1, history_steps, dtype=torch.bool, device=dev)
                f, f_mask = self.history_tokens(m, uv, steps, e, e_mask)
                h = self.encode_heatmap_token(logits) if logits is not None else None
                self.decide(e, e_mask, v.new_zeros(1, d), f, torch.ones_like(f_mask), v, p, h)
            self.train(was_training)
        finally:
            for h in handles:
                h.remove()
        # attention matmuls: q k^T and att v, 2 * 2 * T^2 * D per layer and stage
        s2 = cfg.history_grid ** 2
        n_local = 3 if self.viewpath is not None else 2
        seqs = ([1 + n_tokens + 1 + s2, 2 + n_tokens + 1 + s2 + n_local] if cfg.two_stage
                else [3 + n_tokens + 1 + s2 + n_local])
        attn = sum(4 * t * t * d * cfg.n_layer for t in seqs) + 4 * 49 * d  # + visual cross-attention
        grid = (2 * history_steps * n_tokens * d + 2 * s2 * history_steps * d) if s2 else 0  # logits + sums
        return {"step": counts["conv_linear"] + attn + grid, "darknet": darknet, "reset": reset}
