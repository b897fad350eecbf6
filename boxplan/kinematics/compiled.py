"""The kinematics' scalar formulas for compiled (numba) kernels, one value at a time: the same
definitions as `geometry.wrap_angle` and `derivatives.curvature_of` / `steering_of`, which work on
whole arrays. `boxplan.kinematics` itself does not import this module (nor numba): the refiner's
kernels do.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def wrap(angle: float) -> float:
    """An angle wrapped to (-pi, pi] (`geometry.wrap_angle`, one value)."""
    wrapped = (angle + math.pi) % (2.0 * math.pi) - math.pi  # [-pi, pi): Python's modulo, as numpy's
    return wrapped + 2.0 * math.pi if wrapped <= -math.pi else wrapped
