"""boxplan: learned trajectory planning from 2D object boxes, with safety built in."""

__version__ = "0.1.0"

from boxplan.numba_cache import add_fallback_location as _add_fallback_location

_add_fallback_location()  # only where numba would find no place for the kernels (see numba_cache)
