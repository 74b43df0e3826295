"""`hett-uav train-viewpath`: the view path it writes loads, HETT's training accepts its vocabulary, the
probe trains the same weights through the same function, and bad input is refused before anything is
written."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
import torch

from hett_uav.cli import main
from hett_uav.policy.viewpath import load_viewpath

from .fake_city import TINY, write_root

TINY_RUN = ["--walks", "4", "--steps", "3", "--rounds", "3", "--heldout", "2", "--channels", "4", "--threads", "1"]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("city")
    write_root(path)
    return path


def _code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as e:  # argparse's refusals
        return int(e.code)


def test_the_command_writes_a_view_path_that_hett_training_loads(root, tmp_path, capsys):
    from hett_uav.policy.train import TrainConfig, Trainer

    out = tmp_path / "new" / "vp.safetensors"
    assert main(["train-viewpath", "--data", str(root), "--out", str(out), *TINY_RUN]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    rounds = [ln for ln in lines if ln.startswith("step ")]
    assert [int(ln.split()[1].rstrip(":")) for ln in rounds] == [0, 1, 2, 3]
    assert all("val_seen" in ln and "val_unseen" in ln and "test_unseen" in ln for ln in rounds)
    assert lines[-1].startswith(f"wrote {out} ")
    net = load_viewpath(out)
    assert net.config.cue_channels and net.config.channels == 4
    report = json.loads(out.with_suffix(".json").read_text())
    assert [r["steps"] for r in report["rounds"]] == [0, 1, 2, 3] and report["args"]["walks"] == 4
    assert report["views"] == {"train": 32, "val_seen": 16, "val_unseen": 16, "test_unseen": 16}
    assert sorted(p.name for p in out.parent.iterdir()) == ["vp.json", "vp.safetensors"]  # no temp files left
    cfg = TrainConfig(data=str(root), out=str(tmp_path / "run"), episodes_per_iter=2, steps_per_iter=1, batch_size=2,
                      model=TINY, val_episodes=2, progress=False, view_path_init=str(out))
    tr = Trainer(cfg)  # refuses a view path whose vocabulary is not the one it builds from train_seen
    assert tr.model.config.view_path and tr.model.viewpath.text.vocab.words == net.text.vocab.words
    for (k, a), b in zip(net.state_dict().items(), tr.model.viewpath.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    # a HETT checkpoint holding that view path gives it back, to `--eval` and to the next run's --view-path-init
    from hett_uav.policy.checkpoint import load_trained_view_path, save_checkpoint

    hett = save_checkpoint(tmp_path / "hett.safetensors", tr.model)
    again = Trainer(TrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "run2"), "view_path_init": str(hett)}))
    for (k, a), b, c in zip(net.state_dict().items(), load_trained_view_path(hett).state_dict().values(),
                            again.model.viewpath.state_dict().values(), strict=True):
        assert torch.equal(a, b) and torch.equal(a, c), k


def test_original_walks_to_the_original_annotations_and_builds_their_vocabulary(root, tmp_path):
    from hett_uav.citynav.tasks import Benchmark
    from hett_uav.policy.text import Vocabulary

    city = tmp_path / "city"
    shutil.copytree(root, city)
    original = city / "citynav" / "citynav_train_seen.json"  # the original annotations say it differently
    episodes = json.loads(original.read_text())
    episodes[0]["descriptions"] = ["the crimson car east of the white hall"]
    original.write_text(json.dumps(episodes))
    a, b = tmp_path / "refined.safetensors", tmp_path / "original.safetensors"
    assert main(["train-viewpath", "--data", str(city), "--out", str(a), *TINY_RUN]) == 0
    assert main(["train-viewpath", "--data", str(city), "--out", str(b), "--original", *TINY_RUN]) == 0
    for path, refined in ((a, True), (b, False)):
        words = Vocabulary.build([t.instruction for t in Benchmark(city, refined=refined).tasks("train_seen")]).words
        assert load_viewpath(path).text.vocab.words == words
        assert ("crimson" in words) is not refined
        assert json.loads(path.with_suffix(".json").read_text())["args"]["refined"] is refined


def test_train_data_adds_another_citys_maps_and_never_an_unseen_one(root, tmp_path, capsys):
    """--train-data: the walks spread over both roots' train_seen maps (as many in all), the vocabulary stays
    --data's (HETT's training accepts the file), and a map that is one of --data's unseen maps is refused."""
    from hett_uav.citynav.layout import DataRoot
    from hett_uav.citynav.raster import read_rgb_png, write_rgb_png
    from hett_uav.citynav.tasks import Benchmark
    from hett_uav.policy.text import Vocabulary

    other = tmp_path / "other"
    shutil.copytree(root, other)
    rgb_path = DataRoot(other).rgb_path(Benchmark(other).tasks("train_seen")[0].map_name)
    rgb = read_rgb_png(rgb_path)
    write_rgb_png(rgb_path, 255 - rgb)  # another city's map of the same name
    out = tmp_path / "vp.safetensors"
    assert main(["train-viewpath", "--data", str(root), "--train-data", str(other), "--out", str(out),
                 *TINY_RUN]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["views"]["train"] == 32 and report["args"]["extra_data"] == [str(other)]
    assert sorted(report["train_maps"]) == sorted([str(root), str(other)])
    words = Vocabulary.build([t.instruction for t in Benchmark(root).tasks("train_seen")]).words
    assert load_viewpath(out).text.vocab.words == words
    capsys.readouterr()
    write_rgb_png(rgb_path, rgb)  # now byte for byte --data's map, which is also its unseen splits' map
    bad = tmp_path / "bad.safetensors"
    assert _code(["train-viewpath", "--data", str(root), "--train-data", str(other), "--out", str(bad),
                  *TINY_RUN]) == 2
    assert "no train_seen map that is not one of --data's unseen maps" in capsys.readouterr().err
    assert _code(["train-viewpath", "--data", str(root), "--train-data", str(root), "--out", str(bad),
                  *TINY_RUN]) == 2
    assert "is the --data root itself" in capsys.readouterr().err
    assert _code(["train-viewpath", "--data", str(root), "--train-data", str(other), "--eval", str(out),
                  *TINY_RUN]) == 2
    assert "--train-data goes with training, not --eval" in capsys.readouterr().err
    assert not bad.exists()


def test_the_probe_trains_bit_identical_weights_through_the_same_function(root, tmp_path, capsys):
    script = Path(__file__).parents[2] / "scripts" / "probe_fine_heading.py"
    spec = importlib.util.spec_from_file_location("probe_fine_heading", script)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    a, b = tmp_path / "probe.safetensors", tmp_path / "command.safetensors"
    assert probe.main(["--encoder", "viewpath", "--data", str(root), "--save", str(a), "--lr", "3e-3", "--flip",
                       *TINY_RUN]) == 0
    assert "rule (colour + height, no training)" in capsys.readouterr().out
    assert main(["train-viewpath", "--data", str(root), "--out", str(b), *TINY_RUN]) == 0
    na, nb = load_viewpath(a), load_viewpath(b)
    assert na.text.vocab.words == nb.text.vocab.words
    for (k, x), y in zip(na.state_dict().items(), nb.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    main(["train-viewpath", "--data", str(root), "--out", str(b), *TINY_RUN, "--seed", "1"])
    assert not torch.equal(load_viewpath(b).out.weight, na.out.weight)  # the comparison can tell runs apart


def test_eval_reports_a_trained_view_path_on_the_walks_its_training_reported_on(root, tmp_path, capsys):
    out, rep = tmp_path / "vp.safetensors", tmp_path / "eval.json"
    assert main(["train-viewpath", "--data", str(root), "--out", str(out), *TINY_RUN]) == 0
    trained = json.loads(out.with_suffix(".json").read_text())["rounds"][-1]
    capsys.readouterr()
    assert main(["train-viewpath", "--data", str(root), "--eval", str(out), "--json", str(rep), *TINY_RUN]) == 0
    assert capsys.readouterr().out.startswith("step     3: heading error (deg) train")
    report = json.loads(rep.read_text())
    (row,) = report["rounds"]
    assert row["steps"] == 3 and report["args"]["checkpoint"] == str(out)
    for k, v in trained.items():
        if k.endswith("_deg"):
            assert row[k] == pytest.approx(v, abs=1e-4), k
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json", "vp.json", "vp.safetensors"]


def test_eval_refuses_a_file_that_holds_no_view_path(root, tmp_path, capsys):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert _code(["train-viewpath", "--data", str(root), "--eval", str(bad), *TINY_RUN]) == 2
    assert "x.safetensors" in capsys.readouterr().err
    assert _code(["train-viewpath", "--data", str(root), "--json", str(tmp_path / "r.json"), *TINY_RUN]) == 2
    assert "--json goes with --eval" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.safetensors"]


@pytest.mark.parametrize("extra, message", [
    (["--walks", "0"], "argument --walks: expected a positive integer, got 0"),
    (["--steps", "-2"], "argument --steps: expected a positive integer, got -2"),
    (["--heldout", "many"], "argument --heldout: expected a positive integer, got 'many'"),
    (["--lr", "0"], "argument --lr: expected a positive number"),
    (["--rounds", "5", "--steps", "2"], "rounds (5) cannot exceed steps (2)"),
])
def test_bad_counts_are_refused(root, tmp_path, capsys, extra, message):
    out = tmp_path / "vp.safetensors"
    assert _code(["train-viewpath", "--data", str(root), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hett-uav train-viewpath: error: ") and message in err
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_out_or_a_root_that_is_not_citynav_is_refused_before_rendering(root, tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    (tmp_path / "dir.safetensors").mkdir()
    for argv, message in (
            (["--data", str(root), "--out", str(tmp_path / "a_file" / "vp.safetensors")], "a_file is not a folder"),
            (["--data", str(root), "--out", str(tmp_path / "dir.safetensors")], "is a folder, not a file"),
            (["--data", str(root), "--out", str(tmp_path / "vp.pt")], "must end in .safetensors"),
            (["--data", str(tmp_path), "--out", str(tmp_path / "vp.safetensors")], "is not a CityNav root")):
        assert _code(["train-viewpath", *argv, *TINY_RUN]) == 2, argv
        captured = capsys.readouterr()
        err = captured.err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert "step " not in captured.out  # refused before any walk was rendered
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "dir.safetensors"]
