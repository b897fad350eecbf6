"""Damaged, edited and crafted checkpoints: a CheckpointError naming the file and field, or (for a
change that alters nothing) the same weights; never another exception, never other weights. A
refused resume leaves the run folder as it was."""

from __future__ import annotations

import io
import math
import shutil
import time
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from boxplan.model import CheckpointError, PlannerNet, load_checkpoint, save_checkpoint, train
from boxplan.scene.features import FeatureConfig
from tests.model.helpers import tiny_config, training_case


def _net() -> PlannerNet:
    torch.manual_seed(2)
    return PlannerNet(tiny_config()).eval()


def _rewrite(path: Path, change) -> None:
    """Load the checkpoint dict, let `change` edit it, and save it back (a well-formed archive)."""
    state = torch.load(path, weights_only=True)
    change(state)
    torch.save(state, path)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "net.pt"
    save_checkpoint(path, _net(), {"model": tiny_config().to_dict(), "features": FeatureConfig().to_dict()}, epoch=1)
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished 3-epoch run; resume tests copy its epoch-1 checkpoint into a fresh folder."""
    config, data = training_case(epochs=3)
    out = tmp_path_factory.mktemp("run")
    full = train(config, data, out, progress=False)
    return config, data, out, full


def _part(run, tmp_path: Path) -> Path:
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(run[2] / "epoch_0001.pt", part / "last.pt")
    return part


def test_nan_weights_are_refused_naming_the_tensor(saved, tmp_path, run):
    path = tmp_path / "nan.pt"
    shutil.copy(saved, path)
    _rewrite(path, lambda s: s["model_state"]["head.0.weight" if "head.0.weight" in s["model_state"]
                                              else next(iter(s["model_state"]))].fill_(math.nan))
    with pytest.raises(CheckpointError, match=r"nan\.pt: model_state\[.*\] holds NaN or infinite values"):
        load_checkpoint(path)
    part = _part(run, tmp_path)
    _rewrite(part / "last.pt", lambda s: next(iter(s["model_state"].values())).fill_(math.inf))
    before = _snapshot(part)
    with pytest.raises(CheckpointError, match="model_state"):
        train(run[0], run[1], part, resume=True, progress=False)
    assert _snapshot(part) == before


@pytest.mark.parametrize("content", [b"", b"\x00" * 10, bytes(range(256)) * 40, b"PK\x03\x04garbage"])
def test_random_bytes_are_not_called_objects(tmp_path, content):
    path = tmp_path / "x.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match="x.pt: not a checkpoint") as info:
        load_checkpoint(path)
    assert "objects other than tensors" not in str(info.value)


def test_a_changed_weight_byte_is_caught_by_the_archive_check(saved, tmp_path):
    with zipfile.ZipFile(saved) as archive:
        member = max(archive.infolist(), key=lambda i: i.file_size)
    data = bytearray(saved.read_bytes())
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    data[start + member.file_size // 2] ^= 0x55
    path = tmp_path / "edited.pt"
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"edited\.pt: damaged checkpoint: archive member .* CRC-32"):
        load_checkpoint(path)


@pytest.mark.parametrize(("change", "expected"), [
    (lambda s: s.update(epoch="two"), "field 'epoch' must be an integer >= 0, got 'two'"),
    (lambda s: s.update(epoch=-1), "field 'epoch' must be an integer >= 0"),
    (lambda s: s.update(config=[1]), "field 'config' must be a dict"),
    (lambda s: s["config"].pop("model"), "field 'config' has no 'model' table"),
    (lambda s: s["model_state"].update(extra=1.0), r"model_state\['extra'\] must be a tensor"),
    (lambda s: s["config"]["model"].update(hidden="many"), "ModelConfig.hidden must be an integer"),
    (lambda s: s["config"]["features"]["sample"].update(history_steps="twenty"),
     "config.features: SampleConfig.history_steps must be an integer >= 1, got 'twenty'"),
])
def test_a_bad_field_is_named(saved, tmp_path, change, expected):
    path = tmp_path / "bad.pt"
    shutil.copy(saved, path)
    _rewrite(path, change)
    with pytest.raises(CheckpointError, match=expected) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


def test_a_crafted_config_is_refused_before_the_network_is_built(saved, tmp_path):
    path = tmp_path / "huge.pt"
    shutil.copy(saved, path)
    _rewrite(path, lambda s: s["config"]["model"].update(hidden=40000))
    start = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"weights do not fit the model config: .*linear\.bias: stored \[32\], "
                                              r"the config gives \[40000\]"):
        load_checkpoint(path)
    assert time.perf_counter() - start < 10.0  # building it took 22 s and gigabytes


@pytest.mark.parametrize(("change", "expected"), [
    (lambda s: s["optimizer_state"]["param_groups"][0].update(lr="fast"), r"param_groups\[0\]\.lr must be a number"),
    (lambda s: s["optimizer_state"]["param_groups"][0].update(weight_decay=0.5), r"param_groups\[0\]\.weight_decay"),
    (lambda s: s["optimizer_state"]["param_groups"][0].update(params=[0, 1]), "lists 2 parameters"),
    (lambda s: s["optimizer_state"].pop("state"), "must hold 'param_groups'"),
    (lambda s: s["optimizer_state"]["state"][0].update(exp_avg=torch.zeros(3)), r"state\[0\]\.exp_avg has shape"),
    (lambda s: s["optimizer_state"]["state"][0]["exp_avg_sq"].fill_(math.nan), r"optimizer_state.*NaN"),
    (lambda s: s["optimizer_state"]["state"][0]["step"].fill_(99.0), r"state\[0\]\.step is 99.0, expected 4"),
    (lambda s: s["scheduler_state"].update(last_epoch=7), r"scheduler_state\.last_epoch is 7, this run expects 4"),
    (lambda s: s["scheduler_state"].update(T_max="x"), r"scheduler_state\.T_max"),
    (lambda s: s.update(epoch=99), "field 'epoch' is 99, but the run has 3 epochs"),
    (lambda s: s.update(epoch=2), "field 'history' must hold one record per epoch done"),
    (lambda s: s.update(epoch="two"), "field 'epoch' must be an integer"),
])
def test_a_bad_resume_state_is_named_and_changes_nothing(run, tmp_path, change, expected):
    part = _part(run, tmp_path)
    _rewrite(part / "last.pt", change)
    before = _snapshot(part)
    with pytest.raises(CheckpointError, match=expected) as info:
        train(run[0], run[1], part, resume=True, progress=False)
    assert str(part / "last.pt") in str(info.value)
    assert _snapshot(part) == before


def test_resuming_a_finished_run_trains_nothing_and_keeps_its_history(run, tmp_path):
    part = tmp_path / "done"
    part.mkdir()
    shutil.copy(run[2] / "last.pt", part / "last.pt")
    before = _snapshot(part)
    result = train(run[0], run[1], part, resume=True, progress=False)
    assert result.history == run[3].history and _snapshot(part) == before


def _damage(data: bytes, kind: str, where: float, value: int) -> bytes:
    """Truncate at, overwrite a byte at, or cut a span out at the relative position `where`."""
    i = min(int(where * len(data)), len(data) - 1)
    if kind == "truncate":
        return data[:i]
    if kind == "edit":
        return data[:i] + bytes([value]) + data[i + 1 :]
    return data[:i] + data[i + 1 + value :]


def _without_member(data: bytes, where: float) -> bytes:
    """The archive rewritten without one of its members (a deleted weight file, or data.pkl)."""
    with zipfile.ZipFile(io.BytesIO(data)) as src:
        members = src.infolist()
        drop = members[min(int(where * len(members)), len(members) - 1)].filename
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
            for m in members:
                if m.filename != drop:
                    dst.writestr(m, src.read(m.filename))
    return out.getvalue()


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["truncate", "edit", "cut", "member"]), where=st.floats(0, 1),
       value=st.integers(0, 255))
def test_damaged_checkpoint_is_a_named_error_or_the_same_weights(saved, tmp_path, kind, where, value):
    original = saved.read_bytes()
    damaged = _without_member(original, where) if kind == "member" else _damage(original, kind, where, value)
    path = tmp_path / "damaged.pt"
    path.write_bytes(damaged)
    try:
        model, _ = load_checkpoint(path)
    except CheckpointError as e:
        assert str(path) in str(e)
        return
    want = _net().state_dict()
    assert all(torch.equal(v, want[k]) for k, v in model.state_dict().items())
