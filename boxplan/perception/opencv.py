"""OpenCV, imported where an image is drawn, resized or decoded, and without changing the process.

The planner projects boxes with numpy alone, so `import boxplan.planner` never loads OpenCV. When it
is loaded, its loader prepends its library folder to LD_LIBRARY_PATH in os.environ, for subprocesses
only (its own libraries are loaded by then); `opencv()` puts the variable back as it was, so that
no boxplan import changes the environment.
"""

from __future__ import annotations

import sys
from types import ModuleType

from boxplan.extras import environment_kept


def opencv() -> ModuleType:
    """The cv2 module (imported on the first call, os.environ kept as it was)."""
    if "cv2" in sys.modules:
        return sys.modules["cv2"]
    with environment_kept():
        import cv2
    return cv2
