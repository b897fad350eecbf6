"""Drawing the report's figures leaves matplotlib as the process had it: backend and rcParams."""

from __future__ import annotations

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib", reason="pip install 'boxplan[report]'")


def test_figures_leave_the_backend_and_rcparams_alone() -> None:
    backend = matplotlib.get_backend()
    before = dict(matplotlib.rcParams)
    from boxplan.eval.report import plots

    uri = plots.displacement_figure(np.linspace(0.0, 1.0, 80), np.linspace(0.0, 2.0, 80))
    assert uri.startswith("data:image/png;base64,")
    assert matplotlib.get_backend() == backend
    assert dict(matplotlib.rcParams) == before
