"""Bad input at the boundaries: configs, TOML files, command-line arguments, times outside a log, and
the command line's error reporting (one line naming the problem; a traceback only with --debug)."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from boxplan import cli
from boxplan.kinematics.params import Limits, VehicleParams, load_toml
from boxplan.losses import LossWeights
from boxplan.model import ModelConfig, TrainConfig
from boxplan.perception.noise import NoiseConfig
from boxplan.scene.features import FeatureConfig
from boxplan.scene.samples import SampleConfig
from boxplan.scene.scenario import ScenarioError
from tests.conftest import straight_scenario

# (config class, field, bad value, words the error must hold besides Class.field)
BAD_FIELDS = [
    (SampleConfig, "max_agents", "eight", "integer >= 1"),
    (SampleConfig, "max_agents", 8.5, "integer >= 1"),
    (SampleConfig, "max_agents", -5, "integer >= 1"),
    (SampleConfig, "max_agents", True, "integer >= 1"),
    (SampleConfig, "history_steps", 0, "integer >= 1"),
    (SampleConfig, "history_steps", "twenty", "integer >= 1"),
    (SampleConfig, "future_steps", 0, "integer >= 1"),
    (SampleConfig, "map_points", 1, "integer >= 2"),
    (SampleConfig, "window_stride", 0, "integer >= 1"),
    (SampleConfig, "dt", 0, "finite number > 0"),
    (SampleConfig, "dt", math.nan, "finite number > 0"),
    (SampleConfig, "agent_radius", math.inf, "finite number > 0"),
    (SampleConfig, "map_types", (0, 99), "MapType values"),
    (NoiseConfig, "drop_rate", 1.5, "<= 1"),
    (NoiseConfig, "box_sigma_px", "2", "finite number >= 0"),
    (FeatureConfig, "agent_repr", "boxes", "one of"),
    (FeatureConfig, "noise_seed", -1, "integer >= 0"),
    (FeatureConfig, "ego_fit_window", math.nan, "finite number > 0"),
    (ModelConfig, "dropout", "0.1", "finite number >= 0 and < 1"),
    (ModelConfig, "hidden", 32.0, "integer >= 1"),
    (ModelConfig, "readout", "median", "one of"),
    (TrainConfig, "lr", "1e-3", "finite number > 0"),
    (TrainConfig, "lr", math.inf, "finite number > 0"),
    (TrainConfig, "epochs", 0, "integer >= 1"),
    (TrainConfig, "val_fraction", 1.0, "< 1"),
    (TrainConfig, "grad_clip", -1.0, ">= 0"),
    (LossWeights, "jerk", math.inf, "finite number >= 0"),
    (LossWeights, "collision_margin", "1", "finite number >= 0"),
    (VehicleParams, "wheelbase", 0.0, "> 0"),
    (VehicleParams, "max_steering_angle", 2.0, "< 1.5708"),
    (Limits, "max_speed", math.inf, "finite number > 0"),
    (Limits, "min_lon_accel", 1.0, "< 0"),
]


@pytest.mark.parametrize(("cls", "name", "value", "expected"), BAD_FIELDS,
                         ids=[f"{c.__name__}.{n}={v!r}" for c, n, v, _ in BAD_FIELDS])
def test_config_refuses_a_bad_field_by_name(cls, name, value, expected):
    with pytest.raises(ValueError) as info:
        cls(**{name: value})
    message = str(info.value)
    assert f"{cls.__name__}.{name}" in message and expected in message and repr(value) in message


def test_config_numbers_are_stored_as_floats():
    assert type(SampleConfig(dt=1).dt) is float and type(TrainConfig(lr=1).lr) is float
    assert SampleConfig(map_types=[0, 3]).map_types == (0, 3)  # TOML arrays become tuples


def _toml(tmp_path, text: str):
    path = tmp_path / "cfg.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("text", "field"), [
    ('[features.sample]\nmax_agents = "eight"\n', "SampleConfig.max_agents"),
    ("[features.sample]\nmax_agents = 8.5\n", "SampleConfig.max_agents"),
    ("[features.sample]\nhistory_steps = 0\n", "SampleConfig.history_steps"),
    ("[features.sample]\ndt = 0\n", "SampleConfig.dt"),
    ('[features]\nsample = 3\n', "[features] sample must be a table"),
])
def test_feature_toml_names_the_file_and_field(tmp_path, text, field):
    path = _toml(tmp_path, text)
    with pytest.raises(ValueError) as info:
        FeatureConfig.from_toml(path)
    assert str(path) in str(info.value) and field in str(info.value)


@pytest.mark.parametrize(("text", "field"), [
    ('[train]\nlr = "1e-3"\n', "TrainConfig.lr"),
    ("[train]\nlr = inf\n", "TrainConfig.lr"),
    ('[model]\ndropout = "0.1"\n', "ModelConfig.dropout"),
    ('[loss]\njerk = nan\n', "LossWeights.jerk"),
    ("train = 3\n", "[train] must be a table"),
])
def test_train_toml_names_the_file_and_field(tmp_path, text, field):
    path = _toml(tmp_path, text)
    with pytest.raises(ValueError) as info:
        TrainConfig.from_toml(path)
    assert str(path) in str(info.value) and field in str(info.value)


@pytest.mark.parametrize("load", [FeatureConfig.from_toml, TrainConfig.from_toml, load_toml])
def test_toml_syntax_error_names_the_file(tmp_path, load):
    path = _toml(tmp_path, "[train\nlr = 1\n")
    with pytest.raises(ValueError, match="not valid TOML") as info:
        load(path)
    assert str(path) in str(info.value)
    path.write_bytes(b"\xff\xfe[train]")
    with pytest.raises(ValueError, match="not UTF-8") as info:
        load(path)
    assert str(path) in str(info.value)


def test_missing_toml_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such config file"):
        TrainConfig.from_toml(tmp_path / "none.toml")


@pytest.mark.parametrize(("argv", "expected"), [
    (["data", "cache", "--source", "x", "--out", "o", "--stride", "0"], "--stride: expected an integer >= 1"),
    (["data", "cache", "--source", "x", "--out", "o", "--stride", "-3"], "--stride: expected an integer >= 1"),
    (["data", "cache", "--source", "x", "--out", "o", "--shard-size", "0"], "--shard-size: expected an integer"),
    (["simulate", "--planner", "expert", "--scenarios", "x", "--out", "o", "--duration", "-5"], "--duration"),
    (["simulate", "--planner", "expert", "--scenarios", "x", "--out", "o", "--duration", "nan"], "--duration"),
    (["simulate", "--planner", "expert", "--scenarios", "x", "--out", "o", "--duration", "inf"], "--duration"),
    (["train", "--data", "d", "--out", "o", "--epochs", "0"], "--epochs: expected an integer >= 1"),
    (["ablate", "--grid", "g", "--data", "d", "--out", "o", "--seeds", "0"], "--seeds"),
    (["perception", "render", "--scenario", "s", "--t0", "-1", "--out", "o.png"], "--t0"),
])
def test_bad_arguments_are_refused_before_anything_runs(tmp_path, capsys, monkeypatch, argv, expected):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    assert expected in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_stride_reaches_the_feature_config():
    args = cli.build_parser().parse_args(["data", "cache", "--source", "x", "--out", "o", "--stride", "3"])
    assert cli.feature_config_from(args).sample.window_stride == 3


def test_an_unexpected_error_is_one_line_and_debug_shows_the_traceback(capsys, monkeypatch):
    def broken(args):
        raise KeyError("boom")

    monkeypatch.setitem(cli.COMMANDS, "report", broken)
    argv = ["report", "--run", "r", "--out", "o"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.strip() == "boxplan report: error: KeyError: 'boom' (run with --debug for the traceback)"
    for flags in (["--debug", *argv], [*argv, "--debug"]):
        with pytest.raises(KeyError):
            cli.main(flags)


def test_bad_config_file_is_an_error_line_without_a_traceback(tmp_path):
    config = _toml(tmp_path, '[features.sample]\nmax_agents = "eight"\n')
    argv = ["data", "cache", "--source", "x", "--out", str(tmp_path / "c"), "--config", str(config)]
    run = subprocess.run([sys.executable, "-m", "boxplan.cli", *argv], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert str(config) in run.stderr and "SampleConfig.max_agents" in run.stderr
    assert not (tmp_path / "c").exists()
    debug = subprocess.run([sys.executable, "-m", "boxplan.cli", "--debug", *argv], capture_output=True, text=True,
                           timeout=120)
    assert debug.returncode == 1 and "Traceback" in debug.stderr


def test_a_time_outside_the_log_is_refused_not_clamped():
    s = straight_scenario(steps=50)  # 0.0 to 4.9 s
    assert s.index_at(4.9) == 49 and s.index_at(4.94) == 49 and s.index_at(-0.04) == 0
    for t in (5.0, 99.0, -0.1, math.nan, math.inf):
        with pytest.raises(ScenarioError, match="outside the log"):
            s.index_at(t)


def test_planning_outside_the_log_is_refused():
    from boxplan.model import PlannerNet
    from boxplan.planner import Planner
    from tests.model.helpers import tiny_config

    s = straight_scenario(steps=50)
    planner = Planner(PlannerNet(tiny_config(horizon=80)), FeatureConfig())
    with pytest.raises(ValueError, match="outside the log"):
        planner.plan((s, 7.0), controls=False)


def test_render_after_the_log_end_is_refused(tmp_path, capsys, monkeypatch):
    from boxplan.scene import readers

    monkeypatch.setattr(readers, "read_scenarios", lambda path: [straight_scenario(steps=50)])
    out = tmp_path / "m.png"
    assert cli.main(["perception", "render", "--scenario", "s", "--t0", "30", "--out", str(out)]) == 1
    assert "after the log's end" in capsys.readouterr().err and not out.exists()


def _one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"boxplan {command}: error:") and "\n" not in err and "Traceback" not in err
    return err


@pytest.mark.parametrize(("argv", "command", "expected"), [
    (["train", "--data", "{tmp}/none", "--out", "{tmp}/run"], "train", "none: no manifest.json"),
    (["train", "--data", "{tmp}/none", "--out", "{tmp}/run", "--config", "{tmp}/bad.toml"], "train",
     "bad.toml: not valid TOML"),
    (["ablate", "--grid", "{tmp}/bad.toml", "--data", "{tmp}/none", "--out", "{tmp}/ab"], "ablate",
     "bad.toml: not valid TOML"),
    (["perception", "render", "--scenario", "{tmp}/none.pkl", "--t0", "1", "--out", "{tmp}/m.png"],
     "perception render", "none.pkl"),
    (["data", "cache", "--source", "x", "--out", "{tmp}/c", "--config", "{tmp}/bad.toml"], "data cache",
     "bad.toml: not valid TOML"),
])
def test_bad_input_to_any_command_is_one_error_line(tmp_path, capsys, argv, command, expected):
    (tmp_path / "bad.toml").write_text("[train\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert cli.main([a.format(tmp=tmp_path) for a in argv]) == 1
    assert expected in _one_error_line(capsys, command)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_resume_from_a_damaged_checkpoint_is_one_error_line(tmp_path, capsys):
    from boxplan.scene.cache import build_cache

    build_cache([straight_scenario(steps=110)], tmp_path / "cache", progress=False)
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"\x80\x04not a checkpoint")
    config = _toml(tmp_path, "[train]\nbatch_size = 2\n[model]\nhidden = 16\ncontext = 8\nheads = 2\n")
    argv = ["train", "--data", str(tmp_path / "cache"), "--out", str(run), "--resume", "--quiet",
            "--config", str(config)]
    assert cli.main(argv) == 1
    assert "last.pt: not a checkpoint" in _one_error_line(capsys, "train")
    assert [p.name for p in run.iterdir()] == ["last.pt"]


def test_perception_configs_check_their_fields():
    from boxplan.perception.detector import DetectorConfig
    from boxplan.perception.mosaic import MosaicConfig
    from boxplan.perception.projection import ProjectionConfig
    from boxplan.perception.tracker import TrackerConfig

    for make, field in [(lambda: TrackerConfig(max_age=2.5), "TrackerConfig.max_age"),
                        (lambda: TrackerConfig(match_iou="0.2"), "TrackerConfig.match_iou"),
                        (lambda: DetectorConfig(conf_threshold=math.nan), "DetectorConfig.conf_threshold"),
                        (lambda: DetectorConfig(input_size=(640,)), "DetectorConfig.input_size"),
                        (lambda: ProjectionConfig(near=math.inf), "ProjectionConfig.near"),
                        (lambda: MosaicConfig(width="640"), "MosaicConfig.width")]:
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            make()
