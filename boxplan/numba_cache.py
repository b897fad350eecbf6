"""A place for numba's compiled kernels when the package folder is read-only.

numba picks a cache location for each `cache=True` kernel when the kernel is decorated, that is, when
its module is imported: NUMBA_CACHE_DIR, else the `__pycache__` folder beside the source, else the
user-wide cache under $HOME. With none of them writable (a read-only install, no writable home) the
import itself fails. `add_fallback_location()`, called once by `boxplan/__init__.py`, adds one more
location for that case, last in numba's list: a private folder under the system's temporary folder
(see `boxplan._numba_locator`).

What it changes, and where: nothing at all where the package's own `__pycache__` folders are writable
(a few os.access calls; numba is not imported), or where NUMBA_CACHE_DIR or
NUMBA_CACHE_LOCATOR_CLASSES is set. Otherwise numba's own config object (never os.environ) gets
CACHE_LOCATOR_CLASSES = numba's default locators, in their order, then boxplan's; boxplan's locator
declines every file outside this package, so other libraries' kernels are cached exactly as numba
alone would cache them. numba versions without that setting get CACHE_DIR instead.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
# Folders holding `cache=True` kernels (grep -rn "cache=True" boxplan).
KERNEL_FOLDERS = ("kinematics", "model", "perception", "refine", "scene")
LOCATOR = "boxplan._numba_locator.BoxplanCacheLocator"


def in_tree_writable(package: Path = PACKAGE) -> bool:
    """Whether numba can write its cache beside every kernel's source (`<folder>/__pycache__`)."""
    for name in KERNEL_FOLDERS:
        folder = package / name
        cache = folder / "__pycache__"
        target = cache if cache.is_dir() else folder
        if not os.access(target, os.W_OK | os.X_OK):
            return False
    return True


def add_fallback_location() -> bool:
    """Add boxplan's last-resort cache location to numba's config where it is needed; True if added."""
    if os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
        return False
    if in_tree_writable():
        return False
    from numba.core import caching, config

    if not hasattr(config, "CACHE_LOCATOR_CLASSES"):  # older numba: one directory for every kernel
        from boxplan._numba_locator import private_cache_dir

        folder = private_cache_dir()
        if folder is None:
            return False
        config.CACHE_DIR = str(folder)
        return True
    if LOCATOR in (config.CACHE_LOCATOR_CLASSES or ""):
        return False
    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
    defaults = [f"{c.__module__}.{c.__qualname__}" for c in impl._locator_classes]
    config.CACHE_LOCATOR_CLASSES = ",".join([*defaults, LOCATOR])
    return True
