"""The `boxplan` command's own behaviour: errors, and commands not covered by their stage's tests."""

import cv2

from boxplan import cli
from tests.conftest import shared_data


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "usage: boxplan" in capsys.readouterr().out


def test_bad_source_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    assert cli.main(["data", "cache", "--source", str(tmp_path / "missing"), "--out", str(tmp_path / "c")]) == 1
    err = capsys.readouterr().err
    assert "boxplan data cache: error:" in err and "missing" in err


def test_perception_render_draws_the_mosaic(tmp_path, capsys):
    log = shared_data("scenarionet", "nuscenes_0")
    out = tmp_path / "mosaic.png"
    assert cli.main(["perception", "render", "--scenario", str(log), "--t0", "5", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image.shape == (640, 640, 3)
    assert "agents within 80 m visible" in capsys.readouterr().out
    # boxes are drawn in colour inside the camera cells; the centre cell holds only the white ego arrow
    coloured = (image.max(axis=-1) - image.min(axis=-1)) > 60
    assert coloured[:213].sum() > 100
    assert coloured[220:420, 220:420].sum() == 0
