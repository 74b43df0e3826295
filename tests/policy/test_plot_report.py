"""`hett-uav plot --report` on a report of the built-in city: eval records a label there, not a path."""

import numpy as np
import pytest

from hett_uav.errors import HettError
from hett_uav.policy.cli_plot import _with_bands, report_data_root


def test_the_built_in_city_label_means_the_built_in_city():
    label = {"meta": {"data_root": "built-in synthetic city (synth-v1-seed0-abc)"}}
    assert report_data_root(label, None) is None
    assert report_data_root({"meta": {"data_root": "x", "builtin_city": True}}, None) is None
    assert report_data_root(label, "/my/root") == "/my/root"


def test_a_recorded_root_that_is_gone_is_named(tmp_path):
    with pytest.raises(HettError, match="does not exist here; pass --data"):
        report_data_root({"meta": {"data_root": str(tmp_path / "gone")}}, None)
    assert report_data_root({"meta": {"data_root": str(tmp_path)}}, None) == str(tmp_path)


def test_title_and_legend_sit_in_bands_off_the_map():
    img = np.full((300, 600, 3), 200, np.uint8)
    out = _with_bands(img, "hett val_seen m/1/0  NE 12.0 m")
    assert out.shape[1] == 600 and out.shape[0] > 300 + 40
    assert (out[:20] < 60).mean() > 0.8  # a dark band for the white title, not light map pixels
    band = out.shape[0] - 300 - 32  # the legend band's height (the title band is 32 px)
    assert band > 20 and (out[-band:, :, :] == (255, 60, 200)).all(axis=2).any()  # "... last" goal colour
