"""The learned baselines' networks (Seq2Seq, CMA, MGP) and their config; the agents that fly them and
their training are in `baselines.py`. Kept apart so that `checkpoint.py`, the one loader of every
policy's checkpoint, can build them without importing the training code.

* Seq2Seq (Anderson et al., VLN): instruction encoder (mean of token embeddings) + a GRU over
  [view feature; previous action] -> logits over the six actions.
* CMA (cross-modal attention, VLN-CE): a GRU over the view and previous action whose state attends
  over the instruction tokens and, with that context, over the 4 x 4 view cells; a second GRU -> logits.
* MGP (map-based goal predictor, CityNav): a CNN over the navigation map channels, conditioned on the
  instruction (FiLM), regresses the target as (u, v) in the 410 m frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from itertools import pairwise
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from hett_uav.citynav.teacher import Action
from hett_uav.errors import HettError
from hett_uav.io import config_from_dict
from hett_uav.policy.text import HashedTextEncoder, Vocabulary

N_ACTIONS = len(Action)
LEARNED = ("seq2seq", "cma", "mgp")


class BaselineError(HettError):
    """A baseline that cannot be built, trained or loaded."""


#: Allowed ranges of the integer fields (a checkpoint's sidecar is checked before a network is built).
CONFIG_LIMITS = {"d": (1, 8192), "text_dim": (1, 8192), "text_buckets": (1, 1 << 22), "max_tokens": (1, 4096)}


@dataclass
class BaselineConfig:
    """A learned baseline's network: which one and its widths (saved in its checkpoint)."""

    kind: str = "seq2seq"  # seq2seq, cma, mgp
    d: int = 128
    text_dim: int = 64
    text_buckets: int = 4096
    max_tokens: int = 64

    def __post_init__(self):
        if self.kind not in LEARNED:
            raise BaselineError(f"unknown learned baseline {self.kind!r}; expected one of {', '.join(LEARNED)}")
        for name, (lo, hi) in CONFIG_LIMITS.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise BaselineError(f"{name} = {v!r} is out of range (allowed {lo}..{hi})")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> BaselineConfig:
        return config_from_dict(cls, d, BaselineError, "baseline config")


class ViewCNN(nn.Module):
    """(B, 4, 32, 32) RGB-D -> (B, 64, 4, 4) feature cells."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(4, 32, 3, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
                                 nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU())

    def forward(self, x):
        return self.net(x)


class InstructionEncoder(nn.Module):
    """The baselines' text path: hashed token embeddings projected to width d, (B, N, d) and mask (B, N)."""

    def __init__(self, cfg: BaselineConfig, vocab: Vocabulary):
        super().__init__()
        self.text = HashedTextEncoder(vocab, cfg.text_dim, cfg.text_buckets, cfg.max_tokens)
        self.proj = nn.Linear(cfg.text_dim, cfg.d)

    @property
    def vocab(self) -> Vocabulary:
        return self.text.vocab

    def forward(self, texts: Sequence[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = {k: v.to(device) for k, v in self.text.tokenize(list(texts)).items()}
        e, mask = self.text(tokens)
        return self.proj(e), mask


def masked_mean(e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of (B, N, d) over the valid tokens of mask (B, N) -> (B, d)."""
    m = mask.unsqueeze(-1).to(e.dtype)
    return (e * m).sum(1) / m.sum(1).clamp(min=1)


class ActionPolicy(nn.Module):
    """Seq2Seq or CMA over discrete actions; `forward` on whole sequences, `step` for rollouts."""

    def __init__(self, cfg: BaselineConfig, vocab: Vocabulary):
        super().__init__()
        self.config = cfg
        d = cfg.d
        self.instruction = InstructionEncoder(cfg, vocab)
        self.cnn = ViewCNN()
        self.vis = nn.Linear(64, d)
        self.prev = nn.Embedding(N_ACTIONS + 1, 32)  # index N_ACTIONS = "no previous action"
        self.gru1 = nn.GRUCell(d + 32 + (d if cfg.kind == "seq2seq" else 0), d)
        if cfg.kind == "cma":
            self.q_text = nn.Linear(d, d)
            self.q_vis = nn.Linear(2 * d, d)
            self.gru2 = nn.GRUCell(3 * d, d)
        self.head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, N_ACTIONS))

    def encode_text(self, texts: Sequence[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        return self.instruction(texts, device)  # (B, N, d), (B, N)

    def init_state(self, b: int, device) -> list[torch.Tensor]:
        return [torch.zeros(b, self.config.d, device=device) for _ in range(2)]

    def step(self, view, prev_action, e, e_mask, state):
        """view (B, 4, 32, 32), prev_action (B,) long -> logits (B, 6), new state."""
        cells = self.vis(self.cnn(view).flatten(2).transpose(1, 2))  # (B, 16, d)
        v = cells.mean(1)
        pa = self.prev(prev_action)
        if self.config.kind == "seq2seq":
            h = self.gru1(torch.cat([v, pa, masked_mean(e, e_mask)], -1), state[0])
            return self.head(h), [h, state[1]]
        h1 = self.gru1(torch.cat([v, pa], -1), state[0])
        att = torch.einsum("bd,bnd->bn", self.q_text(h1), e) / math.sqrt(e.shape[-1])
        att = att.masked_fill(~e_mask, float("-inf")).softmax(-1)
        t_ctx = torch.einsum("bn,bnd->bd", att, e)
        q = self.q_vis(torch.cat([h1, t_ctx], -1))
        va = (torch.einsum("bd,bcd->bc", q, cells) / math.sqrt(q.shape[-1])).softmax(-1)
        v_ctx = torch.einsum("bc,bcd->bd", va, cells)
        h2 = self.gru2(torch.cat([h1, t_ctx, v_ctx], -1), state[1])
        return self.head(h2), [h1, h2]

    def forward(self, views, prev, texts, mask):
        """views (B, T, 4, 32, 32), prev (B, T), mask (B, T) -> logits (B, T, 6)."""
        b, t = prev.shape
        e, e_mask = self.encode_text(texts, views.device)
        state = self.init_state(b, views.device)
        out = []
        for k in range(t):
            logits, state = self.step(views[:, k], prev[:, k], e, e_mask, state)
            out.append(logits)
        return torch.stack(out, 1)


class MGPNet(nn.Module):
    """(B, 3, 120, 120) navigation map + instruction -> goal (B, 2) unit (u, v) in [0, 1]."""

    def __init__(self, cfg: BaselineConfig, vocab: Vocabulary):
        super().__init__()
        self.config = cfg
        d = cfg.d
        self.instruction = InstructionEncoder(cfg, vocab)
        chans = [3 + 2, 32, 64, 64, 128]  # + 2 coordinate channels
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3, 2, 1) for a, b in pairwise(chans))
        self.films = nn.ModuleList(nn.Linear(d, 2 * b) for b in chans[1:])
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(128 * 8 * 8, d), nn.ReLU(), nn.Linear(d, 2))

    def forward(self, maps: torch.Tensor, texts: Sequence[str]) -> torch.Tensor:
        t = masked_mean(*self.instruction(texts, maps.device))  # (B, d)
        b, _, h, w = maps.shape
        ys, xs = torch.meshgrid(torch.linspace(0, 1, h, device=maps.device),
                                torch.linspace(0, 1, w, device=maps.device), indexing="ij")
        x = torch.cat([maps, xs.expand(b, 1, h, w), ys.expand(b, 1, h, w)], 1)
        for conv, film in zip(self.convs, self.films, strict=True):
            x = conv(x)
            g, bias = film(t).chunk(2, -1)
            x = F.relu(x * (1 + g[..., None, None]) + bias[..., None, None])
        x = F.adaptive_avg_pool2d(x, 8)
        return torch.sigmoid(self.head(x))


def build_baseline(cfg: BaselineConfig, vocab: Vocabulary) -> nn.Module:
    """The network of a learned baseline (`cfg.kind`), freshly initialised."""
    return MGPNet(cfg, vocab) if cfg.kind == "mgp" else ActionPolicy(cfg, vocab)
