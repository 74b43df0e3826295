"""Bad files give one clear error, no traceback (issue 12, item 7): a bit-flipped GeoTIFF (wherever rasters
load: the vehicle, and `fly` through its simulator), and a mission whose numbers are out of range."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
from harness import MAP

from hett_uav.citynav.raster import read_height_tif, write_height_tif
from hett_uav.errors import FormatError
from hett_uav.onboard.missions import MissionError, load_mission

MISSION = """map: tinytown_block_1
start: [1120, 2120, 1.0]
instruction: "the Saint Aldate Church"
policy: scripted
speedup: {speedup}
expect:
  reach_within_m: 10
  target_landmark: Saint Aldate Church
"""


@pytest.fixture
def corrupt_root(tiny_root, tmp_path):
    """A copy of the tiny city whose height GeoTIFF is zlib-compressed and then has 64 bytes flipped."""
    root = tmp_path / "city"
    subprocess.run(["cp", "-r", str(tiny_root), str(root)], check=True)
    tif = root / "rgbd" / f"{MAP}.tif"
    height, _ = read_height_tif(tif)
    write_height_tif(tif, height, 1000.0, 2240.0, compress=True)
    data = bytearray(tif.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 64):
        data[i] ^= 0xFF
    tif.write_bytes(bytes(data))
    return root, tif


def _run(*args):
    return subprocess.run([sys.executable, "-m", "hett_uav.cli", *args], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, PYTHONUNBUFFERED="1"), check=False)


def test_bit_flipped_geotiff_is_a_format_error_naming_the_file(corrupt_root):
    _, tif = corrupt_root
    with pytest.raises(FormatError, match=f"{tif.name}: corrupt GeoTIFF"):
        read_height_tif(tif)


@pytest.mark.slow
def test_vehicle_and_fly_refuse_a_bit_flipped_geotiff_in_one_line(corrupt_root, tmp_path):
    root, tif = corrupt_root
    p = _run("sim", "--data", str(root), "--map", MAP, "--api-port", "0", "--camera-port", "0", "--gcs-port", "0")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert str(tif) in p.stderr and "corrupt GeoTIFF" in p.stderr
    p = _run("fly", "--data", str(root), "--map", MAP, "--policy", "scripted", "--instruction",
             "the saint aldate church", "--gcs-port", "0", "--no-png", "--log-dir", str(tmp_path / "logs"))
    assert p.returncode != 0 and "Traceback" not in p.stderr + p.stdout, p.stderr
    assert str(tif) in p.stderr and "corrupt GeoTIFF" in p.stderr
    logs = tmp_path / "logs"
    assert not logs.exists() or not any(logs.iterdir()), f"a flight that never started left {list(logs.iterdir())}"


@pytest.mark.parametrize("speedup, message", [("1.0e308", "1e+308 is out of range"),
                                              ("1.0e+400", "inf is out of range"),
                                              ("fast", "expected a number, got 'fast'")])
def test_mission_speedup_out_of_range_is_named(tmp_path, speedup, message):
    path = tmp_path / "m.yaml"
    path.write_text(MISSION.format(speedup=speedup))
    with pytest.raises(MissionError, match=f"speedup.*{re.escape(message)}"):
        load_mission(path)


def test_mission_speedup_written_as_yaml_12_number_is_read_as_one(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text(MISSION.format(speedup="2e1"))
    assert load_mission(path).speedup == 20.0
