"""Nothing half-written (issue 6, item 4): a write that fails midway or a writer killed with SIGKILL leaves
the old file intact. Data files, flight summaries, PNGs, checkpoints and generated cities."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from harness import MAP, wait_until

import hett_uav.io as hio
from hett_uav.citynav import cache
from hett_uav.citynav.formats import (
    load_episodes,
    load_objects,
    save_episodes,
    save_objects,
)
from hett_uav.onboard.logs import FlightLogs


def _fsync_fails(monkeypatch):
    """The disk fills up at the final flush: the temporary file has been written, the rename never happens."""
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(hio.os, "fsync", full)


def _only(folder: Path, *names: str) -> None:
    assert sorted(p.name for p in folder.iterdir()) == sorted(names), "a temporary file was left behind"


def test_failed_writes_keep_the_old_data_files(tiny_root, tmp_path, monkeypatch):
    objects = tmp_path / "objects.json"
    shutil.copy(tiny_root / "cityrefer" / "objects.json", objects)
    before = objects.read_bytes()
    objs = load_objects(objects)
    objs[MAP].pop(1)
    _fsync_fails(monkeypatch)
    with pytest.raises(OSError, match="No space"):
        save_objects(objects, objs)
    assert objects.read_bytes() == before
    _only(tmp_path, "objects.json")


def test_a_serialisation_error_midway_keeps_the_old_file(tmp_path):
    from test_bad_inputs import EPISODE

    path = tmp_path / "citynav_val_seen.json"
    path.write_text(json.dumps([EPISODE]))
    before = path.read_bytes()
    eps = load_episodes(path)
    eps[0].extra["bad"] = object()  # json.dump fails after it has written part of the list
    with pytest.raises(TypeError):
        save_episodes(path, eps * 50)
    assert path.read_bytes() == before
    _only(tmp_path, path.name)


def test_failed_summary_and_png_keep_the_old_ones(tmp_path, monkeypatch):
    logs = FlightLogs(tmp_path / "logs")
    logs.write_summary({"outcome": "arrived"})
    logs.png_path.write_bytes(b"old png")
    _fsync_fails(monkeypatch)
    with pytest.raises(OSError):
        logs.write_summary({"outcome": "telemetry_lost"})
    with pytest.raises(OSError):
        hio.write_bytes(logs.png_path, b"new png")
    monkeypatch.undo()
    logs.close()
    assert json.loads(logs.summary_path.read_text()) == {"outcome": "arrived"}
    assert logs.png_path.read_bytes() == b"old png"
    _only(logs.dir, "summary.json", "flight.png", "flight.tlog", "decisions.jsonl")


_WRITER = """
import sys, time
from hett_uav.io import atomic_write
with atomic_write(sys.argv[1]) as f:
    f.write('{"new": [' + '1,' * 100000)
    f.flush()
    print('half written', flush=True)
    time.sleep(60)
    f.write('1]}')
"""


def test_writer_killed_midway_leaves_the_old_file(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text('{"old": true}')
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "half written"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        p.stdout.close()
    assert json.loads(path.read_text()) == {"old": True}
    # the killed writer's temporary file is hidden (".summary.json.*.tmp") and never mistaken for the file
    assert all(q.name.startswith(".summary.json.") and q.name.endswith(".tmp")
               for q in tmp_path.iterdir() if q != path)


def _tiny_model():
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))
    try:
        from fake_city import tiny_config
    finally:
        sys.path.pop(0)
    from hett_uav.policy.model import HettModel
    from hett_uav.policy.text import Vocabulary

    torch.manual_seed(0)
    return HettModel(tiny_config(), Vocabulary.build(["fly to the merton hall"]))


def test_failed_checkpoint_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    import torch

    from hett_uav.policy.checkpoint import load_checkpoint, save_checkpoint

    model = _tiny_model()
    path = save_checkpoint(tmp_path / "ck.safetensors", model, meta={"epoch": 1})
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    _fsync_fails(monkeypatch)
    with pytest.raises(OSError):
        save_checkpoint(path, model, meta={"epoch": 2})
    monkeypatch.undo()
    assert load_checkpoint(path).meta == {"epoch": 1}
    _only(tmp_path, "ck.safetensors", "ck.json")


def _fail_sidecar(monkeypatch):
    """The tensors were written; the process dies (here: the write fails) before the sidecar is."""
    import hett_uav.policy.checkpoint as ck

    def no_sidecar(path, obj, indent=None):
        raise OSError(errno.EIO, "I/O error")
    monkeypatch.setattr(ck, "write_json", no_sidecar)


def test_crash_between_tensors_and_sidecar_never_loads_mixed_weights(tmp_path, monkeypatch):
    from hett_uav.policy.checkpoint import (
        CheckpointError,
        load_checkpoint,
        save_checkpoint,
    )

    model = _tiny_model()
    path = save_checkpoint(tmp_path / "ck.safetensors", model, meta={"epoch": 1})
    _fail_sidecar(monkeypatch)
    with pytest.raises(OSError):
        save_checkpoint(path, _tiny_model_changed(model), meta={"epoch": 2})
    monkeypatch.undo()
    try:
        ck = load_checkpoint(path)
    except CheckpointError as exc:
        assert "sha256 differs" in str(exc)
    else:
        assert ck.meta == {"epoch": 1}  # only the old pair may load, never new tensors under an old sidecar


def test_crash_between_tensors_and_sidecar_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    from hett_uav.policy.checkpoint import load_checkpoint, save_checkpoint

    model = _tiny_model()
    path = save_checkpoint(tmp_path / "ck.safetensors", model, meta={"epoch": 1})
    _fail_sidecar(monkeypatch)
    with pytest.raises(OSError):
        save_checkpoint(path, _tiny_model_changed(model), meta={"epoch": 2})
    monkeypatch.undo()
    assert load_checkpoint(path).meta == {"epoch": 1}


def _tiny_model_changed(model):
    import torch

    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    return model


@pytest.mark.slow
def test_generator_killed_midway_leaves_the_old_city(tiny_root, tmp_path):
    out = tmp_path / "city"
    shutil.copytree(tiny_root, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    p = subprocess.Popen([sys.executable, "-m", "hett_uav.cli", "data", "synth", "--out", str(out), "--no-progress",
                          "--n-seen-maps", "1", "--n-val-unseen-maps", "1", "--n-test-unseen-maps", "1",
                          "--targets-per-map", "2", "--descriptions-per-target", "1"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        def writing():  # the new city is being written into its temporary sibling
            tmp = [q for q in tmp_path.iterdir() if q.name.startswith(".city.")]
            return tmp and any(f.is_file() for f in tmp[0].rglob("*"))
        wait_until(writing, 60.0, "the generator to start writing", poll_s=0.05)
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    after = {q.relative_to(out): q.read_bytes() for q in out.rglob("*") if q.is_file()}
    assert after == before
    stale = [q for q in tmp_path.iterdir() if q.name.startswith(".city.")]
    assert stale  # a killed process cannot clean up; the next run does:
    assert cache.remove_stale_temps(out) == stale
    assert sorted(q.name for q in tmp_path.iterdir()) == ["city"]


def test_crash_between_the_two_renames_rolls_forward_to_the_new_checkpoint(tmp_path, monkeypatch):
    import os

    import hett_uav.policy.checkpoint as ck

    model = _tiny_model()
    path = ck.save_checkpoint(tmp_path / "ck.safetensors", model, meta={"epoch": 1})
    real_replace = os.replace

    def die_before_the_sidecar_rename(src, dst):
        if str(dst) == str(ck.sidecar_path(path)):  # the tensors are already in place: the commit's 2nd rename
            raise OSError(errno.EIO, "power lost")
        real_replace(src, dst)
    monkeypatch.setattr(os, "replace", die_before_the_sidecar_rename)
    with pytest.raises(OSError):
        ck.save_checkpoint(path, _tiny_model_changed(model), meta={"epoch": 2})
    monkeypatch.undo()
    assert ck.load_checkpoint(path).meta == {"epoch": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.json", "ck.safetensors"]
