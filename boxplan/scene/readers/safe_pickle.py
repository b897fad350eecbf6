"""A restricted unpickler for data files: numpy arrays, dtypes, scalars and plain containers only.

`pickle.load` runs whatever callable a file names, so a crafted `.pkl` can execute code. This
unpickler resolves only the globals numpy needs to rebuild ndarrays, dtypes and numpy scalars
(`numpy.ndarray`, `numpy.dtype`, `numpy[._]core.multiarray._reconstruct` / `scalar`,
`numpy[._]core.numeric._frombuffer` for protocol 5), `set` / `frozenset`, and the latin-1
`_codecs.encode` that protocol-2 pickles use for raw bytes. Plain containers (dict, list, tuple,
str, bytes, int, float, bool, None) need no globals. Anything else raises `UnsafePickleError`
naming the file and the refused global; a truncated or corrupt file raises `ScenarioError`.
"""

from __future__ import annotations

import codecs
import importlib
import io
import pickle
from pathlib import Path
from typing import Any

from boxplan.scene.scenario import ScenarioError


class UnsafePickleError(ScenarioError):
    """A pickle names a global outside the allow-list (it could run code when loaded)."""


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


def _allowed_globals() -> dict[tuple[str, str], Any]:
    import numpy as np

    multiarray = _numpy_core("multiarray")
    numeric = _numpy_core("numeric")
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("__builtin__", "set"): set,  # protocol-2 names, before fix_imports maps them
        ("__builtin__", "frozenset"): frozenset,
        ("_codecs", "encode"): _latin1_encode,
    }
    for prefix in ("numpy.core", "numpy._core"):
        allowed[(f"{prefix}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{prefix}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{prefix}.numeric", "_frombuffer")] = numeric._frombuffer
    return allowed


_ALLOWED: dict[tuple[str, str], Any] | None = None


class RestrictedUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` whose `find_class` admits only the allow-list above.

    `source` names the file in error messages.
    """

    def __init__(self, file: io.BufferedIOBase, source: str = "<bytes>") -> None:
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        global _ALLOWED
        if _ALLOWED is None:
            _ALLOWED = _allowed_globals()
        found = _ALLOWED.get((module, name))
        if found is None:
            raise UnsafePickleError(
                f"{self.source}: refused to unpickle global '{module}.{name}' "
                "(only numpy arrays, dtypes, scalars and plain containers are allowed)"
            )
        return found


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
