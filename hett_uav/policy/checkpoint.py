"""Checkpoints of every policy (HETT and the learned baselines), without pickle: tensors in
`NAME.safetensors`, everything else in the `NAME.json` sidecar; `load_checkpoint` is the one loader.

Sidecar (JSON):
    {"format": "hett-policy", "version": 2, "kind": "hett" | "mgp" | "seq2seq" | "cma",
     "model_config": HettConfig.to_dict() | BaselineConfig.to_dict(),
     "policy_config": PolicyConfig.to_dict() (HETT's control rule) | null (baselines),
     "vocab": Vocabulary.to_json() | null,
     "tensors_sha256": hex digest of the .safetensors file, "meta": {...caller's JSON...}}

Version 1 sidecars (the shipped default among them) are HETT's, written before there were kinds: they
load as kind "hett". The baselines' own earlier format (`"format": "hett-baseline"`, version 1: the
network config under "config") is read too, its tensors digest checked as before.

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
import torch.nn as nn

from hett_uav.errors import HettError
from hett_uav.io import write_bytes, write_json
from hett_uav.policy.baseline_models import LEARNED, ActionPolicy, BaselineConfig, BaselineError, MGPNet, build_baseline
from hett_uav.policy.model import ConfigError, HettConfig, HettModel
from hett_uav.policy.policy import Policy, PolicyConfig, PolicyInputError
from hett_uav.policy.shipped import default_checkpoint_path, sidecar_path  # noqa: F401 (re-exported)
from hett_uav.policy.text import TextEncoderError, Vocabulary

FORMAT = "hett-policy"
VERSION = 2
READS = (1, 2)  # 1: HETT before kinds (no "kind"; the shipped default)
LEGACY_BASELINE_FORMAT = "hett-baseline"  # the baselines' sidecar before this format covered them
KINDS = ("hett",) + LEARNED
EXTRA = "extra/"


class CheckpointError(HettError):
    """A checkpoint that is missing, corrupt, or does not match the network it describes."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the network (eval mode), its policy config (HETT's control rule; None for a
    baseline), caller metadata, extra tensors, and which kind of policy it is."""

    model: nn.Module
    policy_config: PolicyConfig | None
    meta: dict[str, Any] = field(default_factory=dict)
    extra_tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    kind: str = "hett"


def model_kind(model: nn.Module) -> str:
    """The checkpoint kind of a network: "hett" or its baseline kind."""
    if isinstance(model, HettModel):
        return "hett"
    if isinstance(model, (ActionPolicy, MGPNet)):
        return model.config.kind
    raise CheckpointError(f"no checkpoint kind for a {type(model).__name__}")


def save_checkpoint(path: str | Path, model: nn.Module, policy_config: PolicyConfig | None = None,
                    meta: dict[str, Any] | None = None, extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write `path` (.safetensors) and its .json sidecar atomically; returns the tensors path. `model` is a
    HettModel (policy_config: its control rule, default PolicyConfig()) or a learned baseline (no policy
    config)."""
    from safetensors.torch import save

    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint path {path} must end in .safetensors")
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for k, v in (extra_tensors or {}).items():
        tensors[EXTRA + k] = v.detach().cpu().contiguous()
    kind = model_kind(model)
    if kind != "hett" and policy_config is not None:
        raise CheckpointError(f"a {kind} checkpoint has no policy config (HETT's control rule)")
    vocab = getattr(model.text, "vocab", None) if kind == "hett" else model.instruction.vocab
    sidecar = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "model_config": model.config.to_dict(),
        "policy_config": (policy_config or PolicyConfig()).to_dict() if kind == "hett" else None,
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
    """SHA-256 of what the sidecar says the network is (kind, model and policy config, vocabulary). Saves
    store it in the tensors file's own metadata, which `tensors_sha256` covers: neither file can then be
    edited without the other (a sidecar whose config was changed no longer matches). Version 1 sidecars
    have no kind, and their digests were taken without one."""
    part = {k: sidecar.get(k) for k in ("model_config", "policy_config", "vocab")}
    if "kind" in sidecar:
        part["kind"] = sidecar["kind"]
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
    docstring's protocol)."""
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


def read_pair(path: str | Path) -> tuple[bytes, dict[str, Any]]:
    """The tensors bytes and the parsed sidecar of a pair, finishing a save that crashed between its
    renames. CheckpointError when a file is missing or the sidecar is not a JSON object; the format,
    version and digest are the caller's to check."""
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
    if not isinstance(sidecar, dict):
        raise CheckpointError(f"{side}: a checkpoint sidecar is a JSON object")
    return blob, sidecar


def _sidecar_kind(path: Path, sidecar: dict[str, Any]) -> dict[str, Any]:
    """The sidecar in the current layout, with its kind: version 1 HETT sidecars and the baselines' old
    format read as what they are; anything else is refused, naming the file."""
    side = sidecar_path(path)
    fmt, version = sidecar.get("format"), sidecar.get("version")
    if fmt == LEGACY_BASELINE_FORMAT:
        if version != 1 or not isinstance(sidecar.get("config"), dict):
            raise CheckpointError(f"{side}: a {LEGACY_BASELINE_FORMAT!r} sidecar of version {version!r} "
                                  f"(this code reads version 1); retrain it with `hett-uav train --agent KIND`")
        kind = sidecar["config"].get("kind")
        return {"kind": kind, "model_config": sidecar["config"], "policy_config": None,
                "vocab": sidecar.get("vocab"), "tensors_sha256": sidecar.get("tensors_sha256"),
                "meta": sidecar.get("meta")}
    if fmt != FORMAT:
        raise CheckpointError(f"{side}: 'format' is {fmt!r}, not {FORMAT!r}: not a hett-uav policy checkpoint")
    if version not in READS:
        raise CheckpointError(f"{side}: checkpoint version {version!r}, this code reads {READS}")
    if version == 1:
        return {**sidecar, "kind": "hett"}
    if sidecar.get("kind") not in KINDS:
        raise CheckpointError(f"{side}: unknown policy kind {sidecar.get('kind')!r} (expected one of {KINDS})")
    return sidecar


def _build(kind: str, sidecar: dict[str, Any]) -> tuple[nn.Module, PolicyConfig | None]:
    """The freshly initialised network a (range-checked) sidecar describes, and its policy config."""
    vocab = Vocabulary.from_json(sidecar["vocab"]) if sidecar.get("vocab") is not None else None
    if kind == "hett":
        config = HettConfig.from_dict(sidecar.get("model_config"))
        return HettModel(config, vocab), PolicyConfig.from_dict(sidecar.get("policy_config"))
    config = BaselineConfig.from_dict(sidecar.get("model_config"))
    if config.kind != kind:
        raise BaselineError(f"its model_config is a {config.kind} network, its kind says {kind}")
    if vocab is None:
        raise BaselineError("a baseline checkpoint needs its vocabulary")
    return build_baseline(config, vocab), None


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    kind: str | None = "hett") -> Checkpoint:
    """Read a checkpoint pair, verify it and build the network in eval mode. `kind`: the policy it must
    hold ("hett", a baseline kind, or None for any). Raises CheckpointError naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    side = sidecar_path(path)
    blob, raw = read_pair(path)
    sidecar = _sidecar_kind(path, raw)
    digest = hashlib.sha256(blob).hexdigest()
    if digest != sidecar.get("tensors_sha256"):
        raise CheckpointError(
            f"{path}: tensors do not match the sidecar {side.name} (sha256 differs): the file is corrupt, "
            f"truncated, or the pair comes from two different saves"
        )
    got = sidecar["kind"]
    if kind is not None and got != kind:
        raise CheckpointError(f"{path} holds a {got} policy, not {kind}")
    try:
        tensors = load(blob)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file: {e}") from e
    want = _tensors_metadata(blob).get("config_sha256")
    if want is not None and want != config_digest(raw):  # older saves have none: bounds still apply
        raise CheckpointError(f"{side}: its model/policy config or vocabulary was changed after the save "
                              f"(it no longer matches the config digest in {path.name})")
    try:
        model, policy_config = _build(got, sidecar)
    except (ConfigError, PolicyInputError, TextEncoderError, BaselineError, KeyError) as e:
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
    return Checkpoint(model, policy_config, dict(sidecar.get("meta") or {}), extra, got)


def load_policy(path: str | Path, device: str | torch.device = "cpu", detector: Any = None,
                **overrides: Any) -> Policy:
    """The onboard `Policy` of a HETT checkpoint; keyword overrides replace its PolicyConfig fields;
    detector: the grounding memory's detector (with memory="detector", `policy.history`)."""
    ck = load_checkpoint(path, map_location=device, kind="hett")
    cfg = PolicyConfig.from_dict({**ck.policy_config.to_dict(), **overrides})
    return Policy(ck.model, cfg, device, detector)


def load_trained_view_path(path: str | Path):
    """A trained view path from a `hett-uav train-viewpath` file or from a HETT checkpoint whose model has
    one (the shipped default: its frozen first phase); ViewPathError naming the file otherwise."""
    from hett_uav.policy.viewpath import ViewPathError, load_viewpath

    try:
        return load_viewpath(path)
    except ViewPathError as first:
        try:
            model = load_checkpoint(path, kind="hett").model
        except CheckpointError:
            raise first from None
        if getattr(model, "viewpath", None) is None:
            raise ViewPathError(f"{path}: a HETT checkpoint without a view path (its view encoder is the Darknet)") \
                from None
        return model.viewpath.eval()
