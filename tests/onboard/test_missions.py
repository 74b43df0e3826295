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
    verdicts = dict(zip(("m0", "m1"), passed, strict=True))

    def fake_run(m, data_root, work_dir, cancel=None):
        ok = verdicts[m.name]
        return missions.MissionResult(m.name, ok, "arrived" if ok else "step_limit", [] if ok else ["why"])

    monkeypatch.setattr(missions, "run_mission", fake_run)
    assert cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w")]) == code
    write(folder, "instruction: 3\n", "m9.yaml")
    assert cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w")]) == 2
    assert "m9.yaml" in capsys.readouterr().err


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


def _folder_of(tmp_path, n):
    folder = tmp_path / "ms"
    folder.mkdir()
    for i in range(n):
        write(folder, 'instruction: "fly to the merton hall"\npolicy: scripted\n', f"m{i}.yaml")
    return folder


@pytest.mark.parametrize("jobs, most_at_once", [("1", 1), ("2", 2), ("3", 3)])
def test_jobs_fly_missions_at_once_and_keep_each_result(tmp_path, monkeypatch, capsys, jobs, most_at_once):
    """`--jobs N`: up to N missions at once; each keeps its own result, the table and the JSON list them in
    file order whichever ends first, and one failure makes the exit code 5."""
    import json
    import threading
    import time

    from hett_uav import cli
    from hett_uav.onboard import missions

    folder = _folder_of(tmp_path, 3)
    lock, flying, most, started = threading.Lock(), [0], [0], [0]
    gate = threading.Barrier(most_at_once, timeout=10)

    def fake_run(m, data_root, work_dir, cancel=None):
        with lock:
            flying[0] += 1
            started[0] += 1
            most[0] = max(most[0], flying[0])
            first_batch = started[0] <= most_at_once
        if first_batch:
            gate.wait()  # passes only once N missions fly together (BrokenBarrierError otherwise)
        time.sleep({"m0": 0.3, "m1": 0.0, "m2": 0.1}[m.name])  # m0, the first file, ends last
        with lock:
            flying[0] -= 1
        ok = m.name != "m1"
        return missions.MissionResult(m.name, ok, "arrived" if ok else "step_limit", [] if ok else ["why"],
                                      exit_code=0 if ok else 3, log_dir=str(Path(work_dir) / m.name))

    monkeypatch.setattr(missions, "run_mission", fake_run)
    code = cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w"), "--jobs", jobs, "--json"])
    out = capsys.readouterr().out
    assert code == 5
    assert most[0] == most_at_once
    results = json.loads(out.strip().splitlines()[-1])
    assert [(r["name"], r["passed"], r["outcome"], r["exit_code"]) for r in results] == [
        ("m0", True, "arrived", 0), ("m1", False, "step_limit", 3), ("m2", True, "arrived", 0)]
    assert [r["log_dir"] for r in results] == [str(tmp_path / "w" / n) for n in ("m0", "m1", "m2")]
    table = [ln.split()[0] for ln in out.splitlines() if ln.startswith("m") and ("PASS" in ln or "FAIL" in ln)]
    assert table[-3:] == ["m0", "m1", "m2"]
    assert f"{most_at_once} at a time" in out


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_a_bad_jobs_value_is_refused(tmp_path, capsys, value):
    from hett_uav import cli

    folder = _folder_of(tmp_path, 1)
    with pytest.raises(SystemExit) as exc:
        cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w"), "--jobs", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--jobs wants a whole number of missions >= 1" in err and value in err
    assert not (tmp_path / "w").exists()


def test_two_missions_of_one_name_are_refused(tmp_path):
    """Each mission's logs go to WORK_DIR/NAME: two of one name would overwrite each other's."""
    folder = tmp_path / "ms"
    folder.mkdir()
    write(folder, 'name: same\ninstruction: "fly to the merton hall"\n', "a.yaml")
    write(folder, 'name: same\ninstruction: "fly to the church"\n', "b.yaml")
    with pytest.raises(MissionError, match="'same' is also the name of .*a.yaml"):
        collect_missions(folder)


def test_a_runner_error_is_raised_after_the_other_missions_end(tmp_path, monkeypatch, capsys):
    """A mission whose runner fails (here: an OSError) does not stop the others flying at once: they end
    with their results, then the error reaches `mission run` (exit 1, internal error, one line)."""
    import time

    from hett_uav import cli
    from hett_uav.onboard import missions

    folder = _folder_of(tmp_path, 2)
    ended = []

    def fake_run(m, data_root, work_dir, cancel=None):
        if m.name == "m0":
            raise OSError("disk full")
        time.sleep(0.2)
        ended.append(m.name)
        return missions.MissionResult(m.name, True, "arrived", [])

    monkeypatch.setattr(missions, "run_mission", fake_run)
    assert cli.main(["mission", "run", str(folder), "--work-dir", str(tmp_path / "w"), "--jobs", "2"]) == 1
    assert ended == ["m1"]
    assert "internal error: OSError: disk full" in capsys.readouterr().err


def test_real_missions_fly_at_once_each_with_its_own_result_and_logs(tiny_root, tmp_path):
    """Two closed-loop missions flown at once on the tiny city (agent and vehicle processes each): one
    reaches its landmark (exit 0), one is refused before arming (exit 2); each result and folder is its own."""
    import shutil

    from hett_uav.onboard.cli_mission import fly_all

    folder = tmp_path / "ms"
    folder.mkdir()
    for name in ("reach_merton_hall", "refuse_unknown_landmark"):
        shutil.copy(HERE / "missions" / f"{name}.yaml", folder)
    results = fly_all(collect_missions(folder), tiny_root, tmp_path / "w", jobs=2)
    by_name = {r.name: r for r in results}
    assert [r.name for r in results] == ["reach_merton_hall", "refuse_unknown_landmark"]
    assert all(r.passed for r in results), [r.reasons for r in results]
    assert (by_name["reach_merton_hall"].outcome, by_name["reach_merton_hall"].exit_code) == ("arrived", 0)
    assert (by_name["refuse_unknown_landmark"].outcome, by_name["refuse_unknown_landmark"].exit_code) == ("refused", 2)
    assert (tmp_path / "w" / "reach_merton_hall" / "logs" / "summary.json").is_file()
    assert not (tmp_path / "w" / "refuse_unknown_landmark" / "logs").exists()  # refused: nothing flew
    assert "Merton Hall" in (tmp_path / "w" / "reach_merton_hall" / "agent.out").read_text()
