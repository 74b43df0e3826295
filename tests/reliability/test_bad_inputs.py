"""Bad inputs to the tools (issue 6, item 4), through the real CLI (`python -m hett_uav.cli ...` as a
subprocess): each gives one clear line on stderr naming what is wrong, exit code 2, no traceback, and
nothing written. Malformed CityNav files, mission files, unknown maps, missing data roots, instructions
with no landmark, corrupt / mismatched checkpoints, and a checkpoint carrying a pickle payload."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from harness import MAP

EPISODE = {"area": "tinytown", "block": 1, "object_ids": [1], "ann_ids": [0], "descriptions": ["the merton hall"],
           "trajectory": [[1120.0, 2120.0, 62.0, 0.0, 0.0], [1150.0, 2150.0, 62.0, 0.0, 0.0]],
           "marker_positions": [[1175.0, 2175.0, 62.0]], "target_positions": [[1175.0, 2175.0, 27.0]],
           "total_score": 1.0, "dist_marker_to_target": 2.0, "split": "val_seen"}


def cli(*args: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hett_uav.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=cwd, env=dict(os.environ, **(env or {})))


def run_all(cases: dict[str, tuple]) -> dict[str, subprocess.CompletedProcess]:
    """Run CLI cases two at a time (the machine has two cores)."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(cli, *args) for name, args in cases.items()}
        return {name: f.result() for name, f in futures.items()}


def assert_refused(name: str, p: subprocess.CompletedProcess, *fragments: str) -> str:
    """Exit 2, exactly one stderr line of the form `hett-uav CMD: error: ...` containing every fragment."""
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, f"{name}: exit {p.returncode}\n{p.stderr}"
    assert "Traceback" not in p.stderr, f"{name}: traceback\n{p.stderr}"
    assert len(lines) == 1 and lines[0].startswith("hett-uav ") and ": error: " in lines[0], f"{name}: {p.stderr}"
    for frag in fragments:
        assert frag in lines[0], f"{name}: {frag!r} not in {lines[0]!r}"
    return lines[0]


@pytest.fixture(scope="module")
def good_root(tiny_root, tmp_path_factory):
    """The tiny city plus one valid episode file."""
    root = tmp_path_factory.mktemp("goodroot") / "root"
    shutil.copytree(tiny_root, root)
    for folder in ("citynav", "processed_citynav"):
        (root / folder).mkdir()
        (root / folder / "citynav_val_seen.json").write_text(json.dumps([EPISODE]))
    return root


def _variant(base: Path, tmp: Path, name: str, rel: str, content: str | bytes) -> Path:
    root = tmp / name
    shutil.copytree(base, root)
    target = root / rel
    target.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    return root


def _episode(**change) -> str:
    rec = dict(EPISODE)
    for k, v in change.items():
        if v is KeyError:
            rec.pop(k)
        else:
            rec[k] = v
    return json.dumps([rec])


EPISODES_FILE = "citynav/citynav_val_seen.json"
EPISODE_CASES = {  # name: (file content, fragments the error must name)
    "not_json": ("[{\"area\": ", ("citynav_val_seen.json", "not valid JSON", "line 1")),
    "not_a_list": (json.dumps({"area": "x"}), ("citynav_val_seen.json", "expected a JSON list")),
    "missing_field": (_episode(trajectory=KeyError), ("record 0", "'trajectory'", "missing")),
    "short_pose": (_episode(trajectory=[[1.0, 2.0, 3.0, 4.0]]), ("record 0", "'trajectory[0]'", "5 or 6 numbers")),
    "nan_number": (_episode(total_score=float("nan")), ("'total_score'", "finite")),
    "string_number": (_episode(dist_marker_to_target="far"), ("'dist_marker_to_target'", "expected a number")),
    "non_int_ids": (_episode(object_ids=["one"]), ("'object_ids'", "integers")),
    "bool_block": (_episode(block=True), ("'block'", "string or integer")),
    "bad_marker": (_episode(marker_positions=[[1.0, 2.0]]), ("'marker_positions[0]'", "3 numbers")),
    "not_utf8": (b"[\xff\xfe]", ("citynav_val_seen.json", "UTF-8")),
}


def test_malformed_episode_files(good_root, tmp_path):
    assert cli("data", "info", good_root).returncode == 0
    roots = {n: _variant(good_root, tmp_path, n, EPISODES_FILE, c) for n, (c, _) in EPISODE_CASES.items()}
    results = run_all({n: ("data", "info", r) for n, r in roots.items()})
    for name, (_, frags) in EPISODE_CASES.items():
        assert_refused(name, results[name], *frags)


def _objects(mutate) -> str:
    from hett_uav.citynav.formats import load_objects

    raw = {m: {str(i): o.to_json() for i, o in objs.items()} for m, objs in load_objects(OBJECTS_SRC[0]).items()}
    mutate(raw[MAP])
    return json.dumps(raw)


OBJECTS_SRC: list[Path] = []
OBJECT_CASES = {
    "unknown_type": (lambda objs: objs["1"].update(object_type="Spaceship"), ("objects.json", "'object_type'",
                                                                                "Spaceship")),
    "id_mismatch": (lambda objs: objs["1"].update(id=5), ("objects.json", "id 5 does not match its key")),
    "bad_contour": (lambda objs: objs["2"].update(contour=[[1.0]]), ("objects.json", "'contour[0]'")),
    "missing_position": (lambda objs: objs["3"].pop("position"), ("objects.json", "'position'", "missing")),
    "name_not_text": (lambda objs: objs["4"].update(name=42), ("objects.json", "'name'", "string")),
}


def test_malformed_objects_file_and_nothing_written(good_root, tmp_path):
    OBJECTS_SRC[:] = [good_root / "cityrefer" / "objects.json"]
    roots = {n: _variant(good_root, tmp_path, n, "cityrefer/objects.json", _objects(mut))
             for n, (mut, _) in OBJECT_CASES.items()}
    out = {n: tmp_path / f"out-{n}" / "map.png" for n in roots}
    results = run_all({n: ("data", "show", r, "--map", MAP, "--out", out[n]) for n, r in roots.items()})
    for name, (_, frags) in OBJECT_CASES.items():
        assert_refused(name, results[name], *frags)
        assert not out[name].parent.exists() or not any(out[name].parent.iterdir())
    # the flight planner refuses the same file before any link is opened
    p = cli("fly", "--data", roots["unknown_type"], "--instruction", "merton hall", "--policy", "scripted",
            "--log-dir", tmp_path / "never")
    assert_refused("fly unknown_type", p, "'object_type'")
    assert not (tmp_path / "never").exists()


def test_malformed_descriptions_file(good_root, tmp_path):
    bad = {MAP: {"1": [{"landmarks": ["merton hall"]}]}}
    root = _variant(good_root, tmp_path, "desc", "cityrefer/processed_descriptions.json", json.dumps(bad))
    assert_refused("descriptions", cli("data", "audit", root), "processed_descriptions.json", "'target'", "missing")


MISSION_CASES = {  # file text, fragments
    "unknown_field": ("instruction: merton hall\nexpct:\n  reach_within_m: 5\n", ("unknown_field.yaml", "expct")),
    "wrong_type": ("instruction: merton hall\nspeedup: fast\n", ("wrong_type.yaml", "speedup", "number")),
    "bad_choice": ("instruction: merton hall\non_arrival: crash\n", ("bad_choice.yaml", "on_arrival")),
    "bad_expect": ("instruction: merton hall\nexpect:\n  reach_within_m: -3\n", ("bad_expect.yaml", "reach_within_m")),
    "not_yaml": ("instruction: [merton\n  hall: {\n", ("not_yaml.yaml", "YAML")),
}


def test_mission_files_with_a_wrong_field(tmp_path):
    files = {}
    for name, (text, _) in MISSION_CASES.items():
        files[name] = tmp_path / f"{name}.yaml"
        files[name].write_text(text)
    results = run_all({n: ("mission", "check", f) for n, f in files.items()})
    for name, (_, frags) in MISSION_CASES.items():
        assert_refused(name, results[name], *frags)
    # a folder is validated as a whole: one bad file refuses the run before anything flies
    p = cli("mission", "run", tmp_path, "--work-dir", tmp_path / "work")
    assert_refused("folder", p, ".yaml")
    assert not (tmp_path / "work").exists()


def test_unknown_map_missing_root_and_no_landmark(good_root, tmp_path):
    nowhere = tmp_path / "no-such-root"
    cases = {
        "render_unknown_map": ("data", "render", good_root, "--map", "atlantis_block_9", "--out", tmp_path / "r.png"),
        "fly_unknown_map": ("fly", "--data", good_root, "--map", "atlantis_block_9", "--instruction", "merton hall",
                            "--policy", "scripted", "--log-dir", tmp_path / "l1"),
        "info_missing_root": ("data", "info", nowhere),
        "fly_missing_root": ("fly", "--data", nowhere, "--instruction", "merton hall", "--policy", "scripted",
                             "--log-dir", tmp_path / "l2"),
        "no_landmark": ("fly", "--data", good_root, "--instruction", "the purple spaceship", "--policy", "scripted",
                        "--log-dir", tmp_path / "l3"),
        "episode_out_of_range": ("fly", "--data", good_root, "--episode", "val_seen:7", "--policy", "scripted",
                                 "--log-dir", tmp_path / "l4"),
    }
    res = run_all(cases)
    assert_refused("render_unknown_map", res["render_unknown_map"], "atlantis_block_9", MAP)
    assert_refused("fly_unknown_map", res["fly_unknown_map"], "atlantis_block_9")
    assert_refused("info_missing_root", res["info_missing_root"], str(nowhere), "does not exist")
    assert_refused("fly_missing_root", res["fly_missing_root"], str(nowhere), "does not exist")
    line = assert_refused("no_landmark", res["no_landmark"], "nearest known landmarks")
    assert "Merton Hall" in line or "Royal Oak Tavern" in line or "Saint Aldate Church" in line
    assert_refused("episode_out_of_range", res["episode_out_of_range"], "val_seen:7", "1 episodes")
    assert not (tmp_path / "r.png").exists() and not nowhere.exists()
    assert not any((tmp_path / f"l{i}").exists() for i in range(1, 5))  # refused before any log was opened


def test_sim_refuses_unknown_map_and_missing_root(good_root, tmp_path):
    res = run_all({"map": ("sim", "--data", good_root, "--map", "atlantis_block_9", "--api-port", "0",
                           "--gcs-port", "0", "--no-camera"),
                   "root": ("sim", "--data", tmp_path / "nowhere", "--api-port", "0", "--gcs-port", "0",
                            "--no-camera")})
    assert_refused("sim map", res["map"], "atlantis_block_9")
    assert_refused("sim root", res["root"], "nowhere")


# --- checkpoints -------------------------------------------------------------------------------------

class _Payload:
    """Unpickling this runs code: it creates the marker file named in it."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A valid tiny checkpoint pair and its corrupt, mismatched and hostile variants."""
    import hashlib

    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))
    try:
        from fake_city import tiny_config
    finally:
        sys.path.pop(0)
    from hett_uav.policy.checkpoint import save_checkpoint, sidecar_path
    from hett_uav.policy.model import HettModel
    from hett_uav.policy.text import Vocabulary

    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    vocab = Vocabulary.build(["fly to the merton hall", "the royal oak tavern"])
    good = save_checkpoint(d / "good.safetensors", HettModel(tiny_config(), vocab))
    other = save_checkpoint(d / "other.safetensors", HettModel(tiny_config(d_model=48), vocab))
    out = {"good": good, "marker": d / "PWNED"}
    trunc = d / "truncated.safetensors"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    shutil.copy(sidecar_path(good), sidecar_path(trunc))
    out["truncated"] = trunc
    mixed = d / "mixed.safetensors"
    shutil.copy(good, mixed)
    shutil.copy(sidecar_path(other), sidecar_path(mixed))
    out["mixed"] = mixed
    wrongcfg = d / "wrongcfg.safetensors"
    shutil.copy(good, wrongcfg)
    side = json.loads(sidecar_path(good).read_text())
    side["model_config"]["d_model"] = 48
    sidecar_path(wrongcfg).write_text(json.dumps(side))
    out["wrongcfg"] = wrongcfg
    blob = pickle.dumps({"state_dict": _Payload(str(out["marker"]))})
    evil = d / "evil.safetensors"
    evil.write_bytes(blob)
    side = json.loads(sidecar_path(good).read_text())
    side["tensors_sha256"] = hashlib.sha256(blob).hexdigest()  # the digest matches: only the format check is left
    sidecar_path(evil).write_text(json.dumps(side))
    out["evil"] = evil
    evil_pt = d / "hostile.pt"  # a torch.save-style file with no sidecar
    evil_pt.write_bytes(blob)
    out["evil_pt"] = evil_pt
    out["missing"] = d / "absent.safetensors"
    return out


def test_bad_checkpoints_refused_and_pickle_never_run(checkpoints, good_root, tmp_path):
    fly = ("fly", "--data", good_root, "--instruction", "merton hall", "--policy", "hett", "--checkpoint")
    names = ("truncated", "mixed", "wrongcfg", "evil", "evil_pt", "missing")
    res = run_all({n: (*fly, checkpoints[n], "--log-dir", tmp_path / n) for n in names})
    assert_refused("truncated", res["truncated"], "truncated.safetensors", "sha256 differs")
    assert_refused("mixed", res["mixed"], "mixed.safetensors", "sha256 differs")
    assert_refused("wrongcfg", res["wrongcfg"], "wrongcfg.safetensors", "no longer matches the config digest")
    assert_refused("evil", res["evil"], "evil.safetensors", "not a readable safetensors file")
    assert_refused("evil_pt", res["evil_pt"], "hostile.json", "does not exist")
    assert_refused("missing", res["missing"], "absent.safetensors", "does not exist")
    assert not checkpoints["marker"].exists(), "a pickle payload in a checkpoint was executed"
    assert not any((tmp_path / n).exists() for n in names)  # refused before any log was opened
