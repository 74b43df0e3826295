"""A checkpoint's sidecar config is covered by the digest and range-checked (issue 12, item 7): an edited
or absurd config is a one-line CheckpointError naming the file, never a torch allocation traceback."""

from __future__ import annotations

import hashlib
import json

import pytest
from safetensors.torch import load, save

from hett_uav.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, sidecar_path

from .conftest import tiny_config  # noqa: F401 (the fixtures' config)


def _edit_config(path, **changes):
    side = json.loads(sidecar_path(path).read_text())
    side["model_config"].update(changes)
    sidecar_path(path).write_text(json.dumps(side))
    return side


def test_an_edited_sidecar_config_no_longer_matches(model, tmp_path):
    path = save_checkpoint(tmp_path / "ck.safetensors", model)
    _edit_config(path, max_tokens=10 ** 12)
    with pytest.raises(CheckpointError, match="ck.json: its model/policy config .* was changed after the save"):
        load_checkpoint(path)


def test_a_save_without_the_config_digest_is_still_range_checked(model, tmp_path):
    """Checkpoints saved before the digest existed (the tensors file has none): bounds still refuse."""
    path = save_checkpoint(tmp_path / "ck.safetensors", model)
    blob = save(load(path.read_bytes()), metadata={"format": "hett-policy", "version": "1"})
    path.write_bytes(blob)
    side = _edit_config(path, max_tokens=10 ** 12)
    side["tensors_sha256"] = hashlib.sha256(blob).hexdigest()
    sidecar_path(path).write_text(json.dumps(side))
    with pytest.raises(CheckpointError, match=r"ck.json: max_tokens = 1000000000000 is out of range"):
        load_checkpoint(path)
