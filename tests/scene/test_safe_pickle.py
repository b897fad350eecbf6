"""The restricted unpickler: numpy arrays and plain containers in, anything that could run code out."""

from __future__ import annotations

import collections
import functools
import os
import pickle
import subprocess
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan.scene.readers.safe_pickle import DEFAULT_FACTORIES, UnsafePickleError, safe_load, safe_loads
from boxplan.scene.scenario import ScenarioError
from tests.conftest import shared_data


class _RunsShell:
    """Unpickling this would call os.system(command)."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class _TouchesFile:
    """Unpickling this would call Path(marker).touch(), reached through builtins.getattr."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path(self.marker).touch, ())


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
    """b is a copy of a: same types all the way down (dict subclasses and their factories included)."""
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, dict):
        assert list(a) == list(b)  # same keys in the same order
        if isinstance(a, collections.defaultdict):
            assert a.default_factory is b.default_factory
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple, collections.deque)):
        assert len(a) == len(b) and getattr(a, "maxlen", None) == getattr(b, "maxlen", None)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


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
    [functools.partial(int), eval, Path("x"), types.SimpleNamespace(a=1)],
    ids=["functools.partial", "builtins.eval", "pathlib", "SimpleNamespace"],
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


# ----------------------------------------------------------------------------- containers ScenarioNet writes


def _containers() -> dict:
    """The containers ScenarioNet's converters and MetaDrive's summaries store, and their plain friends."""
    return {
        # ScenarioDescription.get_number_summary keeps this one a defaultdict(int).
        "num_moving_objects_each_type": collections.defaultdict(int, {"VEHICLE": 52, "PEDESTRIAN": 15}),
        "by_lane": collections.defaultdict(list, {"12": [np.arange(3.0)], "13": []}),
        "nested": collections.defaultdict(dict, {"a": collections.defaultdict(set, {"b": {1, 2}})}),
        "no_factory": collections.defaultdict(None, {"x": 1}),
        "counter_factory": collections.defaultdict(collections.Counter),
        "ordered": collections.OrderedDict([("z", 1), ("a", np.float32(2.0)), ("m", None)]),
        "counts": collections.Counter({"LANE_STATE_GO": 3, "LANE_STATE_STOP": 1}),
        "queue": collections.deque([1, 2, 3], maxlen=5),
        "complex": complex(1.5, -2.0),
        "slice": slice(1, 10, 2),
        "range": range(2, 9, 3),
        "bytearray": bytearray(b"\x00\xffraw"),
        "scalars": [np.float32(1.25), np.int64(-7), np.bool_(True), np.str_("LANE"), np.uint8(200)],
        "dtypes": [np.dtype("<f4"), np.dtype(">i8"), np.dtype([("x", "<f8"), ("valid", "?")])],
        "array": np.arange(12, dtype=np.float32).reshape(4, 3),
    }


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_scenarionet_containers_round_trip_with_their_types(protocol: int) -> None:
    data = _containers()
    _assert_same(data, safe_loads(pickle.dumps(data, protocol=protocol)))


def test_protocol_2_python2_names_map_to_python3_types() -> None:
    data = pickle.dumps(collections.defaultdict(int, a=1), protocol=2)
    assert b"__builtin__\nlong" in data  # how protocol 0-2 pickles name int
    loaded = safe_loads(data)
    assert type(loaded) is collections.defaultdict and loaded.default_factory is int and loaded == {"a": 1}
    assert safe_loads(pickle.dumps(range(3), protocol=2)) == range(3)  # written as __builtin__.xrange


@pytest.mark.parametrize("prefix", ["numpy.core", "numpy._core"])
def test_numpy_1_and_2_module_names_both_load(prefix: str) -> None:
    """numpy 1.x pickles name `numpy.core.multiarray`, numpy 2.x `numpy._core.multiarray`."""
    data = {"a": np.arange(6.0).reshape(2, 3), "s": np.float32(0.5), "d": np.dtype("<i2")}
    written = pickle.dumps(data, protocol=2).replace(b"numpy._core.", prefix.encode() + b".")
    assert written.count(prefix.encode() + b".multiarray\n") == 2  # _reconstruct and scalar
    _assert_same(data, safe_loads(written))
    # Protocol 5 rebuilds arrays with numeric._frombuffer(buffer, dtype, shape, order).
    raw = np.array([1.5, -2.0]).tobytes()
    frombuffer = (
        f"c{prefix}.numeric\n_frombuffer\n(".encode() + b"C\x10" + raw
        + b"cnumpy\ndtype\n(Vf8\nI00\nI01\ntR(I2\ntVC\ntR."
    )  # fmt: skip
    np.testing.assert_array_equal(safe_loads(frombuffer), [1.5, -2.0])


@settings(max_examples=60, deadline=None)
@given(
    data=st.recursive(
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False)
        | st.text(max_size=5)
        | st.binary(max_size=5),
        lambda inner: (
            st.lists(inner, max_size=3)
            | st.lists(inner, max_size=3).map(tuple)
            | st.dictionaries(st.text(max_size=3), inner, max_size=3)
            | st.dictionaries(st.text(max_size=3), inner, max_size=3).map(
                lambda d: collections.defaultdict(list, d)
            )
            | st.dictionaries(st.text(max_size=3), inner, max_size=3).map(collections.OrderedDict)
        ),
        max_leaves=12,
    ),
    protocol=st.integers(0, pickle.HIGHEST_PROTOCOL),
)
def test_any_plain_data_loads_as_pickle_loads_it(data: object, protocol: int) -> None:
    written = pickle.dumps(data, protocol=protocol)
    _assert_same(pickle.loads(written), safe_loads(written))


# ----------------------------------------------------------------------------- smuggled code


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (os.system, f"{os.system.__module__}.system"),  # 'posix.system' on Linux
        (eval, "builtins.eval"),
        (exec, "builtins.exec"),
        (getattr, "builtins.getattr"),
        (subprocess.Popen, "subprocess.Popen"),
        (functools.partial(os.system, "true"), "functools.partial"),
    ],
    ids=["os.system", "eval", "exec", "getattr", "Popen", "partial"],
)
def test_defaultdict_with_a_code_running_factory_is_refused(factory, name: str) -> None:
    written = pickle.dumps(collections.defaultdict(factory, {"a": 1}))
    with pytest.raises(UnsafePickleError, match="evil.pkl: refused to unpickle global") as err:
        safe_loads(written, "evil.pkl")
    assert f"'{name}'" in str(err.value)


def _live_payloads(marker: Path) -> dict[str, tuple[object, bool]]:
    """Pickles that create `marker` under plain pickle: on load, or (True) when a missing key is read."""
    touch = f"touch {marker}"
    return {
        "factory partial(os.system)": (collections.defaultdict(functools.partial(os.system, touch)), True),
        "os.system inside a defaultdict": (collections.defaultdict(int, {"x": _RunsShell(touch)}), False),
        "os.system inside an OrderedDict": (collections.OrderedDict([("x", _RunsShell(touch))]), False),
        "getattr(Path, 'touch')": (collections.defaultdict(list, {"x": _TouchesFile(marker)}), False),
    }


@pytest.mark.parametrize("payload", list(_live_payloads(Path("m"))))
def test_smuggled_payload_is_refused_and_its_side_effect_never_happens(tmp_path: Path, payload: str) -> None:
    marker = tmp_path / "ran"
    obj, on_missing_key = _live_payloads(marker)[payload]
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(obj))
    # The payload is live: plain pickle runs it.
    loaded = pickle.loads(path.read_bytes())
    if on_missing_key:
        loaded["any key"]
    assert marker.exists()
    marker.unlink()
    with pytest.raises(UnsafePickleError, match=f"{path}: refused to unpickle global"):
        safe_load(path)
    assert not marker.exists()


def test_build_cannot_swap_a_defaultdict_factory_afterwards() -> None:
    # defaultdict(int), then BUILD (None, {'default_factory': numpy.dtype}): setattr after construction.
    crafted = b"ccollections\ndefaultdict\n(c__builtin__\nint\ntR(N}Vdefault_factory\ncnumpy\ndtype\nstb."
    assert pickle.loads(crafted).default_factory is np.dtype  # what plain pickle makes of it
    with pytest.raises(UnsafePickleError, match="crafted.pkl: refused to unpickle global 'numpy.dtype' as a"):
        safe_loads(crafted, "crafted.pkl")
    # Another admitted global named as the factory at construction is refused the same way.
    with pytest.raises(UnsafePickleError, match="'_codecs.encode' as a defaultdict's default_factory"):
        safe_loads(b"ccollections\ndefaultdict\n(c_codecs\nencode\ntR.", "crafted.pkl")


def test_build_cannot_give_an_ordered_dict_attributes() -> None:
    # OrderedDict(), then BUILD {'get': numpy.dtype}: would shadow .get for whoever reads it.
    crafted = b"ccollections\nOrderedDict\n)R}Vget\ncnumpy\ndtype\nsb."
    assert pickle.loads(crafted).get is np.dtype
    with pytest.raises(
        UnsafePickleError, match=r"crafted.pkl: refused a collections.OrderedDict .*\['get'\]"
    ):
        safe_loads(crafted, "crafted.pkl")


def test_build_cannot_change_an_admitted_function_for_the_process() -> None:
    from boxplan.scene.readers.safe_pickle import _numpy_core

    frombuffer = _numpy_core("numeric")._frombuffer
    before = frombuffer.__defaults__
    # _frombuffer, then BUILD (None, {'__defaults__': ('x',)}): plain pickle would set it.
    crafted = b"cnumpy._core.numeric\n_frombuffer\n(N}V__defaults__\n(Vx\ntstb."
    with pytest.raises(ScenarioError, match="crafted.pkl: not a readable pickle.*read-only"):
        safe_loads(crafted, "crafted.pkl")
    assert frombuffer.__defaults__ == before
    with pytest.raises(ScenarioError, match="read-only"):  # the latin-1 default of _codecs.encode stays
        safe_loads(b"c_codecs\nencode\n(N}V__defaults__\n(Vrot13\ntstb.", "crafted.pkl")
    assert safe_loads(b"c_codecs\nencode\n(Vabc\ntR.") == b"abc"


@pytest.mark.parametrize(
    "name",
    [
        "copy_reg._reconstructor",  # protocol 0-1 reconstruction of any object (Python 2 name)
        "copyreg._reconstructor",
        "copyreg.__newobj__",
        "__builtin__.reduce",  # maps to functools.reduce
        "builtins.__import__",
        "builtins.getattr",
        "builtins.type",
        "builtins.object",
        "collections.namedtuple",
        "collections.UserDict",
        "numpy.load",
        "numpy.frombuffer",
        "_codecs.decode",
    ],
)
def test_every_other_global_is_refused_by_name(name: str) -> None:
    module, attr = name.rsplit(".", 1)
    with pytest.raises(UnsafePickleError, match=f"crafted.pkl: refused to unpickle global '{name}'"):
        safe_loads(f"c{module}\n{attr}\n.".encode(), "crafted.pkl")


def test_subclass_of_an_admitted_container_is_refused() -> None:
    # A subclass is pickled under its own name, which is not admitted, at every protocol.
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        with pytest.raises(UnsafePickleError, match="refused to unpickle global '.*_Evil'"):
            safe_loads(pickle.dumps(_Evil(int), protocol=protocol), "crafted.pkl")


def test_protocol_0_objects_come_through_copy_reg_and_are_refused() -> None:
    written = pickle.dumps(_Plain(), protocol=0)
    assert written.startswith(b"ccopy_reg\n_reconstructor\n")
    with pytest.raises(UnsafePickleError, match="refused to unpickle global 'copy_reg._reconstructor'"):
        safe_loads(written, "crafted.pkl")


class _Evil(collections.defaultdict):
    """A defaultdict subclass."""


class _Plain:
    """Any object: protocol 0 rebuilds it through copy_reg._reconstructor."""


def test_factories_are_plain_types() -> None:
    assert all(isinstance(f, type) for f in DEFAULT_FACTORIES)
    for f in DEFAULT_FACTORIES:
        assert isinstance(f(), (list, dict, set, frozenset, tuple, int, float, complex, str, bytes,
                                collections.deque))  # fmt: skip
