from pathlib import Path

import pytest

from hett_uav.onboard.missions import MissionError, collect_missions, load_mission

HERE = Path(__file__).parent


def write(tmp_path, text, name="m.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_test_missions_validate():
    ms = collect_missions(HERE / "missions")
    assert {m.name for m in ms} >= {"reach_merton_hall", "refuse_unknown_landmark", "operator_takeover",
                                    "watched_by_mavproxy"}


def test_repo_missions_validate():
    folder = HERE.parents[1] / "missions"
    if not any(folder.glob("*.yaml")):
        pytest.skip("no built-in missions yet")
    assert collect_missions(folder)


def test_a_full_mission(tmp_path):
    m = load_mission(write(tmp_path, """
name: x
map: a_block_1
start: [1, 2, 0.5]
instruction: go to the hall
speedup: 4
expect: {reach_within_m: 15, target_xy: [3, 4]}
"""))
    assert m.start == (1.0, 2.0, 0.5) and m.expect.reach_within_m == 15.0 and m.expect.target_xy == (3.0, 4.0)


@pytest.mark.parametrize("text, field", [
    ("instruction: x\nspeeedup: 3\n", "speeedup"),
    ("instruction: x\nstart: [1, 2]\n", "start"),
    ("instruction: x\nstart: [1, two, 3]\n", "start[1]"),
    ("instruction: x\nspeedup: -1\n", "speedup"),
    ("instruction: ''\n", "instruction"),
    ("map: a_block_1\n", "instruction"),
    ("instruction: x\nexpect: {reach_within: 3}\n", "expect.reach_within"),
    ("instruction: x\nexpect: {reach_within_m: 3}\n", "expect.reach_within_m"),
    ("instruction: x\nexpect: {refuse_to_start: yes please}\n", "expect.refuse_to_start"),
    ("instruction: x\nexpect: {operator_takeover_at_step: 1.5}\n", "expect.operator_takeover_at_step"),
    ("instruction: x\npolicy: magic\n", "policy"),
])
def test_wrong_field_is_named(tmp_path, text, field):
    p = write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(p)
    assert str(p) in str(info.value) and f"field '{field}'" in str(info.value)


def test_bad_yaml_and_missing_paths(tmp_path):
    with pytest.raises(MissionError, match="not valid YAML"):
        load_mission(write(tmp_path, "instruction: [unclosed\n"))
    with pytest.raises(MissionError, match="no such mission"):
        collect_missions(tmp_path / "nope.yaml")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissionError, match="no \\*.yaml"):
        collect_missions(tmp_path / "empty")


@pytest.mark.parametrize("passed, code", [((True, True), 0), ((True, False), 5)])
def test_mission_run_exit_codes(tmp_path, monkeypatch, capsys, passed, code):
    """`mission run`: 0 when every mission passed, EXIT_FLIGHT_FAILED (5) when one failed; 2 on a bad file."""
    from hett_uav import cli
    from hett_uav.onboard import missions

    folder = tmp_path / "ms"
    folder.mkdir()
    for i in range(2):
        write(folder, 'instruction: "fly to the merton hall"\npolicy: scripted\n', f"m{i}.yaml")
    verdicts = iter(passed)

    def fake_run(m, data_root, work_dir):
        ok = next(verdicts)
        return missions.MissionResult(m.name, ok, "arrived" if ok else "step_limit", [] if ok else ["why"])

    monkeypatch.setattr(missions, "run_mission", fake_run)
    assert cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w")]) == code
    write(folder, "instruction: 3\n", "m9.yaml")
    assert cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w")]) == 2
    assert "m9.yaml" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from tinycity import make_tiny_city

    return make_tiny_city(tmp_path_factory.mktemp("tiny"))


@pytest.mark.parametrize("body, problem", [
    ('map: nowhere_block_3\ninstruction: "Merton Hall"\npolicy: scripted\n', "nowhere_block_3"),
    ('episode: "val_seen:99"\npolicy: scripted\n', "val_seen"),
    ('instruction: "Merton Hall"\npolicy: scripted\nexpect:\n  target_landmark: "Nope Tower"\n  reach_within_m: 10\n',
     "Nope Tower"),
    ('instruction: "the Eiffel Tower"\npolicy: scripted\n', "nearest known landmarks"),
    ('instruction: "Merton Hall"\npolicy: scripted\nstart: [5, 5, 0]\n', "outside"),
    ('instruction: "Merton Hall"\npolicy: scripted\nexpect:\n  refuse_to_start: true\n', "expects a refusal"),
])
def test_mission_check_validates_against_the_data(tiny_root, tmp_path, capsys, body, problem):
    from hett_uav.cli import main

    path = write(tmp_path, body)
    assert main(["mission", "check", str(path), "--data", str(tiny_root)]) == 2
    cap = capsys.readouterr()
    out = cap.out + cap.err
    assert ("NOT OK" in out or "error:" in out) and problem in out


def test_mission_check_passes_a_good_mission(tiny_root, capsys):
    from hett_uav.cli import main

    assert main(["mission", "check", str(HERE / "missions" / "reach_merton_hall.yaml"),
                 "--data", str(tiny_root)]) == 0


def test_mission_run_reports_the_agents_own_error_line(tiny_root, tmp_path):
    from hett_uav.onboard.missions import run_mission

    m = load_mission(write(tmp_path, 'map: tinytown_block_1\ninstruction: "the Eiffel Tower"\npolicy: scripted\n'))
    r = run_mission(m, tiny_root, tmp_path / "work")
    assert not r.passed
    assert any("hett-uav fly: error: the instruction mentions no landmark" in x for x in r.reasons), r.reasons
