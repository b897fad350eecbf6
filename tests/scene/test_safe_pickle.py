"""The restricted unpickler: numpy arrays and plain containers in, anything that could run code out."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from boxplan.scene.readers.safe_pickle import UnsafePickleError, safe_load, safe_loads
from boxplan.scene.scenario import ScenarioError
from tests.conftest import shared_data


class _RunsShell:
    """Unpickling this would call os.system(command)."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def _sample() -> dict:
    return {
        "f8": np.linspace(0.0, 1.0, 7).reshape(7, 1),
        "i4": np.arange(6, dtype=np.int32).reshape(2, 3),
        "bool": np.array([True, False]),
        "str": np.array(["LANE", "CROSSWALK"]),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "structured": np.zeros(2, dtype=[("a", "f4"), ("b", "i8")]),
        "scalar": np.float64(2.5),
        "int_scalar": np.int64(-3),
        "dtype": np.dtype("f4"),
        "set": {1, 2, 3},
        "frozen": frozenset({"a"}),
        "nested": [("x", 1, 2.0, None, True, b"raw")],
    }


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numpy_and_plain_containers_round_trip(protocol: int) -> None:
    data = _sample()
    _assert_same(data, safe_loads(pickle.dumps(data, protocol=protocol)))


def test_code_running_pickle_is_refused_and_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"tracks": _RunsShell(f"touch {marker}")}))
    with pytest.raises(UnsafePickleError) as err:
        safe_load(path)
    message = str(err.value)
    assert str(path) in message
    assert f"{os.system.__module__}.system" in message  # 'posix.system' on Linux
    assert not marker.exists()


@pytest.mark.parametrize(
    "obj",
    [collections.OrderedDict(a=1), eval, Path("x")],
    ids=["OrderedDict", "builtins.eval", "pathlib"],
)
def test_other_globals_are_refused(obj: object) -> None:
    with pytest.raises(UnsafePickleError, match="refused to unpickle global"):
        safe_loads(pickle.dumps(obj), "crafted.pkl")


def test_codecs_encode_only_for_latin1() -> None:
    # Protocol 0: GLOBAL _codecs.encode, then ('abc', 'rot13'), REDUCE, STOP.
    crafted = b"c_codecs\nencode\n(Vabc\nVrot13\ntR."
    with pytest.raises(ScenarioError, match="crafted.pkl"):
        safe_loads(crafted, "crafted.pkl")
    latin1 = b"c_codecs\nencode\n(Vabc\nVlatin1\ntR."
    assert safe_loads(latin1) == b"abc"


def test_truncated_pickle_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(_sample())[:-40])
    with pytest.raises(ScenarioError, match="cut.pkl: not a readable pickle") as err:
        safe_load(path)
    assert not isinstance(err.value, UnsafePickleError)


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="absent.pkl: cannot read"):
        safe_load(tmp_path / "absent.pkl")


def test_real_scenarionet_files_load_like_pickle() -> None:
    folder = shared_data("scenarionet")
    for path in sorted(folder.glob("*/*.pkl")):
        with open(path, "rb") as f:
            expected = pickle.load(f)  # the shared data is trusted; this is the reference
        got = safe_load(path)
        assert got.keys() == expected.keys()
        if "tracks" in got:
            some = next(iter(expected["tracks"]))
            np.testing.assert_array_equal(
                got["tracks"][some]["state"]["position"], expected["tracks"][some]["state"]["position"]
            )
