"""Checkpoints without pickle: tensors in `NAME.safetensors`, everything else in the `NAME.json` sidecar.

Sidecar (JSON):
    {"format": "hett-policy", "version": 1,
     "model_config": HettConfig.to_dict(), "policy_config": PolicyConfig.to_dict(),
     "vocab": Vocabulary.to_json() | null,
     "tensors_sha256": hex digest of the .safetensors file, "meta": {...caller's JSON...}}

The tensors file's own metadata holds `config_sha256` (`config_digest`: model and policy config and the
vocabulary), so the digest covers the sidecar's config too; every config value is range-checked
(`model.CONFIG_LIMITS`) before a network is built.

A save stages both files completely (`NAME.safetensors.new`, `NAME.json.new`, each written atomically)
before it renames either into place, tensors first. A crash before the renames leaves the old pair; a crash
between them leaves new tensors beside the staged new sidecar, which `load_checkpoint` then renames into
place (roll forward). So a checkpoint is always the old one or the new one, never a mix. The digest ties
the pair together: a truncated or edited file, or a pair from two different runs, raises `CheckpointError`
instead of loading silently wrong weights. `extra_tensors` (e.g. a flattened optimizer state for resuming)
are stored in the same safetensors file under the prefix "extra/".
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from hett_uav.errors import HettError
from hett_uav.io import write_bytes, write_json
from hett_uav.policy.model import ConfigError, HettConfig, HettModel
from hett_uav.policy.policy import Policy, PolicyConfig, PolicyInputError
from hett_uav.policy.shipped import default_checkpoint_path, sidecar_path  # noqa: F401 (re-exported)
from hett_uav.policy.text import TextEncoderError, Vocabulary

FORMAT = "hett-policy"
VERSION = 1
EXTRA = "extra/"


class CheckpointError(HettError):
    """A checkpoint that is missing, corrupt, or does not match the network it describes."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the network (eval mode), its policy config, caller metadata, extra tensors."""

    model: HettModel
    policy_config: PolicyConfig
    meta: dict[str, Any] = field(default_factory=dict)
    extra_tensors: dict[str, torch.Tensor] = field(default_factory=dict)


def save_checkpoint(path: str | Path, model: HettModel, policy_config: PolicyConfig | None = None,
                    meta: dict[str, Any] | None = None, extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write `path` (.safetensors) and its .json sidecar atomically; returns the tensors path."""
    from safetensors.torch import save

    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {path} must end in .safetensors")
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for k, v in (extra_tensors or {}).items():
        tensors[EXTRA + k] = v.detach().cpu().contiguous()
    vocab = getattr(model.text, "vocab", None)
    sidecar = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": model.config.to_dict(),
        "policy_config": (policy_config or PolicyConfig()).to_dict(),
        "vocab": vocab.to_json() if vocab is not None else None,
        "meta": meta or {},
    }
    try:
        json.dumps(sidecar)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint meta must be JSON-serialisable: {e}") from e
    blob = save(tensors, metadata={"format": FORMAT, "version": str(VERSION),
                                   "config_sha256": config_digest(sidecar)})
    sidecar["tensors_sha256"] = hashlib.sha256(blob).hexdigest()
    write_pair(path, blob, sidecar)
    return path


def config_digest(sidecar: dict[str, Any]) -> str:
    """SHA-256 of what the sidecar says the network is (model and policy config, vocabulary). Saves store it
    in the tensors file's own metadata, which `tensors_sha256` covers: neither file can then be edited
    without the other (a sidecar whose config was changed no longer matches)."""
    part = {k: sidecar.get(k) for k in ("model_config", "policy_config", "vocab")}
    return hashlib.sha256(json.dumps(part, sort_keys=True, separators=(",", ":")).encode("utf-8")).hexdigest()


def _tensors_metadata(blob: bytes) -> dict[str, str]:
    """The `__metadata__` of a safetensors blob (its JSON header), {} if it has none."""
    try:
        n = int.from_bytes(blob[:8], "little")
        header = json.loads(blob[8:8 + n]) if 0 < n <= len(blob) - 8 else {}
    except (ValueError, UnicodeDecodeError):
        return {}
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    return meta if isinstance(meta, dict) else {}


def write_pair(path: Path, blob: bytes, sidecar: dict[str, Any]) -> None:
    """Write a tensors + sidecar pair: stage both files completely, then rename tensors first (the module
    docstring's protocol). The baselines' checkpoints are written the same way."""
    side = sidecar_path(path)
    write_bytes(_staged(path), blob)
    write_json(_staged(side), sidecar, indent=1)
    os.replace(_staged(path), path)
    os.replace(_staged(side), side)


def copy_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Copy a checkpoint pair with the same staging as a save (so `dst` is the old pair or the new one);
    the source pair must match its digest. Returns the destination tensors path."""
    src, dst = Path(src), Path(dst)
    if dst.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {dst} must end in .safetensors")
    try:
        blob, sidecar = src.read_bytes(), json.loads(sidecar_path(src).read_text(encoding="utf-8"))
        digest = sidecar.get("tensors_sha256")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as e:
        raise CheckpointError(f"cannot read checkpoint {src}: {e}") from e
    if digest != hashlib.sha256(blob).hexdigest():
        raise CheckpointError(f"{src} does not match the digest in {sidecar_path(src)}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_pair(dst, blob, sidecar)
    return dst


def _staged(path: Path) -> Path:
    return path.with_name(path.name + ".new")


def _roll_forward(path: Path, side: Path, digest: str) -> bool:
    """Finish a save that crashed between its two renames: the staged sidecar that matches the tensors."""
    staged = _staged(side)
    try:
        if json.loads(staged.read_text(encoding="utf-8")).get("tensors_sha256") != digest:
            return False
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return False
    os.replace(staged, side)
    return True


def read_pair(path: str | Path, fmt: str) -> tuple[bytes, dict[str, Any]]:
    """The tensors bytes and the parsed sidecar of a pair whose sidecar says `format: fmt`, finishing a
    save that crashed between its renames. CheckpointError when a file is missing or not that format;
    the digest is the caller's to check (after its version check)."""
    path = Path(path)
    side = sidecar_path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    blob = path.read_bytes()
    if _staged(side).is_file() and not _staged(path).is_file():
        _roll_forward(path, side, hashlib.sha256(blob).hexdigest())
    if not side.is_file():
        raise CheckpointError(f"checkpoint file {side} does not exist")
    try:
        sidecar = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{side}: not a readable JSON checkpoint sidecar: {e}") from e
    if not isinstance(sidecar, dict) or sidecar.get("format") != fmt:
        raise CheckpointError(f"{side}: 'format' is not {fmt!r}")
    return blob, sidecar


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint pair, verify it and build the network in eval mode. Raises CheckpointError."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    side = sidecar_path(path)
    blob, sidecar = read_pair(path, FORMAT)
    digest = hashlib.sha256(blob).hexdigest()
    if sidecar.get("version") != VERSION:
        raise CheckpointError(f"{side}: checkpoint version {sidecar.get('version')!r}, this code reads {VERSION}")
    if digest != sidecar.get("tensors_sha256"):
        raise CheckpointError(
            f"{path}: tensors do not match the sidecar {side.name} (sha256 differs): the file is corrupt, "
            f"truncated, or the pair comes from two different saves"
        )
    try:
        tensors = load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file: {e}") from e
    want = _tensors_metadata(blob).get("config_sha256")
    if want is not None and want != config_digest(sidecar):  # older saves have none: bounds still apply
        raise CheckpointError(f"{side}: its model/policy config or vocabulary was changed after the save "
                              f"(it no longer matches the config digest in {path.name})")
    try:
        config = HettConfig.from_dict(sidecar.get("model_config"))
        policy_config = PolicyConfig.from_dict(sidecar.get("policy_config"))
        vocab = Vocabulary.from_json(sidecar["vocab"]) if sidecar.get("vocab") is not None else None
        model = HettModel(config, vocab)
    except (ConfigError, PolicyInputError, TextEncoderError, KeyError) as e:
        raise CheckpointError(f"{side}: {e}") from e
    extra = {k[len(EXTRA):]: v for k, v in tensors.items() if k.startswith(EXTRA)}
    state = {k: v for k, v in tensors.items() if not k.startswith(EXTRA)}
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensors (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensors (e.g. {unexpected[:3]})")
        if wrong:
            k = wrong[0]
            parts.append(f"{len(wrong)} shape mismatches (e.g. {k}: file {tuple(state[k].shape)}, "
                         f"config {tuple(expected[k].shape)})")
        raise CheckpointError(f"{path}: weights do not match the config in {side.name}: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
    model.to(map_location).eval()
    return Checkpoint(model, policy_config, dict(sidecar.get("meta") or {}), extra)


def load_policy(path: str | Path, device: str | torch.device = "cpu", **overrides: Any) -> Policy:
    """The onboard `Policy` of a checkpoint; keyword overrides replace its PolicyConfig fields."""
    ck = load_checkpoint(path, map_location=device)
    cfg = PolicyConfig.from_dict({**ck.policy_config.to_dict(), **overrides})
    return Policy(ck.model, cfg, device)
