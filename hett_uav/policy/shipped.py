"""Where the shipped checkpoint pair lives, without importing torch (so `fly` can check a checkpoint
request, and start its simulator, before the network is loaded)."""

from __future__ import annotations

from pathlib import Path


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar of a `.safetensors` checkpoint path."""
    return Path(path).with_suffix(".json")


def default_checkpoint_path() -> Path | None:
    """The shipped default checkpoint (trained on the built-in city by scripts/train_default.sh), if installed."""
    from importlib import resources

    path = Path(str(resources.files("hett_uav").joinpath("assets", "hett_default.safetensors")))
    return path if path.exists() and sidecar_path(path).exists() else None
