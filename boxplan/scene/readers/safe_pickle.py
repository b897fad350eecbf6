"""A restricted unpickler for data files: numpy arrays, dtypes, scalars and plain containers only.

`pickle.load` calls whatever callable a file names, so a crafted `.pkl` can run code. This
unpickler resolves only the globals that plain data is rebuilt from:
- numpy: `numpy.ndarray`, `numpy.dtype`, and `multiarray._reconstruct`, `multiarray.scalar`,
  `numeric._frombuffer` (protocol 5) under both `numpy.core` (numpy 1.x) and `numpy._core`
  (numpy 2.x), whichever numpy is installed;
- builtins: `PLAIN_TYPES` (set, frozenset, list, dict, tuple, int, float, complex, str, bytes,
  bytearray, bool, slice, range), also under the Python 2 names protocol 0-2 pickles write
  (`__builtin__.long` for int, `__builtin__.xrange` for range);
- collections: `defaultdict`, `OrderedDict`, `Counter`, `deque` (ScenarioNet's converters store
  `defaultdict(int)` counters in a scenario's `metadata['number_summary']` and in
  `dataset_summary.pkl`);
- the latin-1 `_codecs.encode` that protocol 0-2 pickles use for raw bytes.
Anything else raises `UnsafePickleError` naming the file and the refused global; a truncated or
corrupt file raises `ScenarioError`.

Each admitted global only builds data, whatever arguments the file passes it, so nothing outside
the list can be reached. Two more rules close what a file could still carry:
- a defaultdict's `default_factory` is called later, by whoever reads a missing key, so it must be
  None or one of `DEFAULT_FACTORIES` (plain-data types); it is checked when the file builds the
  defaultdict and again after loading (a BUILD opcode can set it afterwards), and anything else
  raises `UnsafePickleError` naming the factory. `defaultdict` itself is a permitted factory (it
  builds an empty defaultdict without a factory);
- OrderedDict and Counter instances have a `__dict__` that a BUILD opcode could fill (for
  example to shadow `get`), so one that carries any attribute after loading is refused.
Functions and the recorded container classes are handed out wrapped in `_Global`, whose
attributes cannot be set: a BUILD opcode on a plain function would otherwise change its
`__defaults__` for the whole process. The types handed out as they are (`PLAIN_TYPES`, deque,
numpy's ndarray and dtype) are built-in types, whose attributes cannot be set either.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import collections
import functools
import importlib
import io
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

from boxplan.scene.scenario import ScenarioError


class UnsafePickleError(ScenarioError):
    """A pickle names a global outside the allow-list (it could run code when loaded)."""


# Builtin types a pickle may name and call with any arguments: calling one builds data only.
PLAIN_TYPES: tuple[type, ...] = (
    set, frozenset, list, dict, tuple, int, float, complex, str, bytes, bytearray, bool, slice, range,
)  # fmt: skip

# What a defaultdict may build its missing values with.
DEFAULT_FACTORIES: tuple[type, ...] = (
    list, dict, set, frozenset, tuple, int, float, complex, str, bytes, bool,
    collections.OrderedDict, collections.Counter, collections.deque, collections.defaultdict,
)  # fmt: skip

REFUSED_HINT = "only numpy arrays, dtypes, scalars and plain containers are allowed"


class _Global:
    """A callable the unpickler hands out for an admitted global; none of its attributes can be set.

    `name` is the global's dotted name, `target` the object it stands for, `call` what calling it
    runs (`target` itself, or a builder that records what it made).
    """

    __slots__ = ("name", "target", "call")

    def __init__(self, name: str, target: Any, call: Callable[..., Any] | None = None) -> None:
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "target", target)
        object.__setattr__(self, "call", call or target)

    def __call__(self, *args: Any) -> Any:
        return self.call(*args)

    def __setattr__(self, key: str, value: object) -> None:
        raise AttributeError(f"global '{self.name}' is read-only")

    def __delattr__(self, key: str) -> None:
        raise AttributeError(f"global '{self.name}' is read-only")

    def __repr__(self) -> str:
        return f"<admitted global {self.name}>"


def _numpy_core(module: str) -> Any:
    """numpy's private core module (`numpy._core.*` in numpy 2, `numpy.core.*` before)."""
    try:
        return importlib.import_module(f"numpy._core.{module}")
    except ImportError:  # numpy < 2
        return importlib.import_module(f"numpy.core.{module}")


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    """`_codecs.encode` as protocol-2 pickles use it (str -> bytes), limited to latin-1."""
    if codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError(f"_codecs.encode with encoding {encoding!r} is not allowed")
    return text.encode("latin1")


@functools.cache
def _allowed_globals() -> dict[tuple[str, str], Any]:
    """(module, name) -> what the unpickler hands out, for every global but the recorded containers."""
    import numpy as np

    multiarray = _numpy_core("multiarray")
    numeric = _numpy_core("numeric")
    allowed: dict[tuple[str, str], Any] = {("builtins", t.__name__): t for t in PLAIN_TYPES}
    allowed[("collections", "deque")] = collections.deque
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    allowed[("_codecs", "encode")] = _Global("_codecs.encode", _latin1_encode)
    for prefix in ("numpy.core", "numpy._core"):
        for module, name, target in (
            ("multiarray", "_reconstruct", multiarray._reconstruct),
            ("multiarray", "scalar", multiarray.scalar),
            ("numeric", "_frombuffer", numeric._frombuffer),
        ):
            allowed[(f"{prefix}.{module}", name)] = _Global(f"{prefix}.{module}.{name}", target)
    return allowed


def _python3_name(module: str, name: str) -> tuple[str, str]:
    """A global's Python 3 name; protocol 0-2 pickles may write Python 2 names (`__builtin__.long`)."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _name_of(obj: object) -> str:
    """The dotted name a global goes by, for error messages."""
    if isinstance(obj, _Global):
        return obj.name
    module = getattr(obj, "__module__", None) or type(obj).__module__
    return f"{module}.{getattr(obj, '__qualname__', type(obj).__qualname__)}"


class RestrictedUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` whose `find_class` admits only the allow-list above.

    `source` names the file in error messages.
    """

    def __init__(self, file: io.BufferedIOBase, source: str = "<bytes>") -> None:
        super().__init__(file)
        self.source = source
        self._made: list[Any] = []
        self._containers = {
            ("collections", "defaultdict"): _Global(
                "collections.defaultdict", collections.defaultdict, self._defaultdict
            ),
            ("collections", "OrderedDict"): _Global(
                "collections.OrderedDict", collections.OrderedDict, self._recorder(collections.OrderedDict)
            ),
            ("collections", "Counter"): _Global(
                "collections.Counter", collections.Counter, self._recorder(collections.Counter)
            ),
        }

    def find_class(self, module: str, name: str) -> Any:
        key = _python3_name(module, name)
        found = self._containers.get(key)
        if found is None:
            found = _allowed_globals().get(key)
        if found is None:
            raise UnsafePickleError(
                f"{self.source}: refused to unpickle global '{module}.{name}' ({REFUSED_HINT})"
            )
        return found

    def load(self) -> Any:
        data = super().load()
        for made in self._made:
            self._check_made(made)
        return data

    def _recorder(self, cls: type) -> Callable[..., Any]:
        def build(*args: Any) -> Any:
            made = cls(*args)
            self._made.append(made)
            return made

        return build

    def _defaultdict(self, *args: Any) -> collections.defaultdict:
        factory = args[0] if args else None
        if isinstance(factory, _Global):  # the file named a wrapped global: use what it stands for
            self._check_factory(factory.target, factory)
            factory = factory.target
        else:
            self._check_factory(factory)
        made = collections.defaultdict(factory, *args[1:])
        self._made.append(made)
        return made

    def _check_factory(self, factory: object, named: object = None) -> None:
        if factory is None or any(factory is f for f in DEFAULT_FACTORIES):
            return
        allowed = ", ".join(_name_of(f) for f in DEFAULT_FACTORIES)
        raise UnsafePickleError(
            f"{self.source}: refused to unpickle global '{_name_of(named or factory)}' as a defaultdict's "
            f"default_factory (allowed: None, {allowed})"
        )

    def _check_made(self, made: Any) -> None:
        """A recorded container after loading: still plain data (a BUILD opcode may have changed it)."""
        if isinstance(made, collections.defaultdict):
            self._check_factory(made.default_factory)
        elif vars(made):
            names = sorted(str(k) for k in vars(made))
            raise UnsafePickleError(
                f"{self.source}: refused a {_name_of(type(made))} that carries attributes {names} "
                f"(a plain container has none)"
            )


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data` with `RestrictedUnpickler`; `source` names it in errors."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated or corrupt: EOFError, UnpicklingError, ValueError, ...
        raise ScenarioError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from exc


def safe_load(path: str | Path) -> Any:
    """Read and unpickle the file at `path` with `RestrictedUnpickler`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from exc
    return safe_loads(data, str(path))
