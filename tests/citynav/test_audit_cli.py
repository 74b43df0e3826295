"""The annotation audit on the hand-made root, and `hett-uav data` smoke tests."""

import json

import cv2
import pytest

from hett_uav.citynav.audit import audit, classify, find_mentions
from hett_uav.cli import main

from .conftest import INSTRUCTIONS, MAP_A

NAMES = ["Merton Hall", "One Stop", "St John's College", "Hall"]


def test_classify_rules():
    assert classify("The car at One Stop.", ["One Stop"], NAMES) == (None, "consistent")
    assert classify("The car in the parking lot.", ["parking lot"], NAMES)[0] == "deletion"
    assert classify("The car at One Stop.", [], NAMES)[0] == "missing"
    assert classify("The car at One Stop by Merton Hall.", ["One Stop"], NAMES)[0] == "missing"
    assert classify("The car at One Stop.", ["Merton Hall"], NAMES)[0] == "major"
    assert classify("The car at One Stop.", ["one stopp"], NAMES)[0] == "minor"
    assert classify("The car at Oen Stop.", ["One Stop"], NAMES)[0] == "minor"
    # possessives and case do not count as typos; a nested name ("Hall") is not a second mention
    assert classify("St John's College's lawn, next to MERTON HALL's gate.", ["St John's College", "Merton Hall"],
                    NAMES) == (None, "consistent")
    assert [m.name for m in find_mentions("behind merton hall", NAMES)] == ["Merton Hall"]


def test_audit_counts_and_scores(tiny_root):
    report = audit(tiny_root)
    assert set(report.counts) == {"train_seen", "val_seen"}
    want = {"missing": 0, "minor": 0, "major": 0, "deletion": 0}
    for t in INSTRUCTIONS:
        if t[5]:
            want[t[5]] += 1
    assert report.counts["train_seen"] == want
    assert report.counts["val_seen"] == {"missing": 0, "minor": 2, "major": 0, "deletion": 0}
    assert report.totals == {"train_seen": 6, "val_seen": 3}
    s = report.scores
    assert s["minor"]["precision"] == 1.0 and s["minor"]["recall"] == pytest.approx(4 / 5)
    assert s["major"] == {"precision": 1.0, "recall": 1.0, "true_positives": 1, "found": 1, "injected": 1}
    refined = audit(tiny_root, refined=True)
    assert sum(refined.counts["train_seen"].values()) == 0
    assert "deletion" in report.table() and "precision" in report.table()


def test_cli_info_render_show_audit(tiny_root, tmp_path, capsys):
    assert main(["data", "info", str(tiny_root)]) == 0
    out = capsys.readouterr().out
    assert MAP_A in out and "train_seen" in out and "refined" in out and "original" in out
    view = tmp_path / "view.png"
    assert main(["data", "render", str(tiny_root), "--map", MAP_A, "--pose", "1040,2040,60,0.5",
                 "--out", str(view)]) == 0
    img = cv2.imread(str(view))
    assert img.shape == (224 + 46, 224 * 2 + 8, 3)  # RGB | depth, and the depth colour bar under the depth
    bar = img[224 + 4:224 + 18, 232:]
    assert (bar[:, 0, 1].astype(int) > bar[:, -1, 1].astype(int) + 100).all()  # near yellow .. far purple
    assert (img[224:, :224] == 255).all()  # no bar under the RGB view
    shown = tmp_path / "map.png"
    assert main(["data", "show", str(tiny_root), "--map", MAP_A, "--out", str(shown), "--max-px", "400"]) == 0
    legend = cv2.imread(str(shown))
    assert legend.shape == (400 + 58, 400, 3)  # the map and its legend band
    assert ((legend[400:] == (0, 230, 255)).all(axis=2)).any()  # the landmark outline's key (BGR)
    rep = tmp_path / "audit.json"
    assert main(["data", "audit", str(tiny_root), "--json", str(rep)]) == 0
    doc = json.loads(rep.read_text())
    assert doc["counts"]["train_seen"]["major"] == 1 and doc["findings"]
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_cli_bad_input_exits_non_zero(tiny_root, tmp_path, capsys):
    assert main(["data", "render", str(tiny_root), "--map", "nowhere_block_1", "--out", str(tmp_path / "v.png")]) == 2
    assert "nowhere_block_1" in capsys.readouterr().err
    assert main(["data", "render", str(tiny_root), "--map", MAP_A, "--pose", "1,2,3", "--out",
                 str(tmp_path / "v.png")]) == 2
    assert "x,y,z,yaw_rad" in capsys.readouterr().err
    assert main(["data", "render", str(tiny_root), "--map", MAP_A, "--pose", "0,0,60,0", "--out",
                 str(tmp_path / "v.png")]) == 2
    assert "outside map" in capsys.readouterr().err
    assert main(["data", "info", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "v.png").exists()
    with pytest.raises(SystemExit) as e:
        main(["data"])
    assert e.value.code == 2


def test_cli_synth_passes_seed_and_size_flags(tmp_path, monkeypatch, capsys):
    import hett_uav.citynav.cache as cache

    calls = []

    def fake_generate_into(out, progress=True, **kw):
        calls.append((out, progress, kw))
        return out

    monkeypatch.setattr(cache, "generate_into", fake_generate_into)
    out = tmp_path / "city"
    assert main(["data", "synth", "--out", str(out), "--seed", "3", "--targets-per-map", "2", "--no-progress"]) == 0
    where, progress, kw = calls[0]
    assert where == out and progress is False and kw["seed"] == 3 and kw["targets_per_map"] == 2
    assert "n_seen_maps" in kw  # every generator size flag is passed on, at its default unless given
    with pytest.raises(SystemExit):
        main(["data", "synth", "--out", str(out), "--targets-per-map", "many"])


def test_vocabulary_flags_misspelt_common_words():
    from hett_uav.citynav.audit import Vocabulary

    corpus = ["The red car parked south of One Stop."] * 6 + ["Two cars parked by the roof."] * 5
    vocab = Vocabulary(corpus + ["A car prked at One Stpo."], protected=NAMES)
    assert vocab.typos("The red car prked souht of One Stop.") == [("prked", "parked"), ("souht", "south")]
    assert vocab.typos("Two car parked.") == []  # "car" / "cars" is a suffix variant, not a typo
    assert classify("The red car prked at One Stop.", ["One Stop"], NAMES, vocab)[0] == "minor"
    assert classify("The red car parked at One Stop.", ["One Stop"], NAMES, vocab)[0] is None


def test_typo_mentions_change_each_word_a_little():
    names = ["The White Hart", "Co-op Food"]
    assert [m.name for m in find_mentions("the white car in the Co-op Food parking lot", names)] == ["Co-op Food"]
    assert [(m.name, m.edits) for m in find_mentions("south of The White Halt", names)] == [("The White Hart", 1)]
