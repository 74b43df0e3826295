"""`hett-uav fly` refusals: each a one-line error, exit 2, and nothing started (no simulator, no link)."""

import pytest

from hett_uav.cli import main
from tinycity import make_tiny_city


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return str(make_tiny_city(tmp_path_factory.mktemp("tiny")))


@pytest.mark.parametrize("extra, message", [
    (["--instruction", "go to the Eiffel Tower"], "nearest known landmarks"),
    (["--instruction", "Merton Hall", "--map", "nowhere_block_3"], "nowhere_block_3"),
    (["--instruction", "Merton Hall", "--start", "5,5,0"], "outside"),
    (["--instruction", "Merton Hall", "--connect", "udpin:127.0.0.1:0"], "--camera"),
    (["--instruction", "Merton Hall", "--checkpoint", "/nonexistent/ck.safetensors"], "does not exist"),
    (["--episode", "val_seen:0"], "val_seen"),
])
def test_refusals(root, tmp_path, capsys, extra, message):
    code = main(["fly", "--data", root, "--log-dir", str(tmp_path / "logs"), *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.startswith("hett-uav fly: error:")
    assert not (tmp_path / "logs" / "flight.tlog").exists()


def test_bad_start_syntax(root, capsys):
    with pytest.raises(SystemExit) as info:
        main(["fly", "--data", root, "--instruction", "Merton Hall", "--start", "1,2"])
    assert info.value.code == 2 and "x,y,yaw_rad" in capsys.readouterr().err
