"""boxplan's last-resort numba cache locator (see boxplan.numba_cache): used only for boxplan's own
kernels, and only when numba found no other writable location for them.

The folder is `<tmp>/boxplan-numba-<uid>`, used only if this user owns it and nobody else may write
it (numba's cache files are pickles: a folder another user can write would let them run code in this
process); otherwise a fresh private folder for this process (compiled again by the next one)."""

from __future__ import annotations

import os
import stat
import tempfile
from functools import cache
from pathlib import Path

from numba.core import caching

from boxplan.numba_cache import PACKAGE

_UserWide = getattr(caching, "UserWideCacheLocator", None) or caching._UserWideCacheLocator


def _private(folder: Path) -> bool:
    try:
        st = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077


@cache
def private_cache_dir() -> Path | None:
    """A folder only this user can write, under the system's temporary folder; None if there is none."""
    shared = Path(tempfile.gettempdir()) / f"boxplan-numba-{os.getuid()}"
    try:
        shared.mkdir(mode=0o700, exist_ok=True)
    except OSError:
        pass
    if _private(shared) and os.access(shared, os.W_OK | os.X_OK):
        return shared
    try:
        return Path(tempfile.mkdtemp(prefix="boxplan-numba-"))
    except OSError:
        return None


class BoxplanCacheLocator(_UserWide):
    """numba's user-wide locator, rooted in `private_cache_dir()`, for files inside boxplan only."""

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._cache_path = os.path.join(str(private_cache_dir()), self.get_suitable_cache_subpath(py_file))

    @classmethod
    def from_function(cls, py_func, py_file):
        if not Path(py_file).resolve().is_relative_to(PACKAGE) or private_cache_dir() is None:
            return None
        return super().from_function(py_func, py_file)
