"""The verification figure: its title fits inside the figure whatever the number of panels."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest

from contractlearn.scaling import StateScaling
from contractlearn.systems import Box
from contractlearn.verify.branch import Partition
from contractlearn.verify.figure import slices_figure

TITLE = "double_pendulum, contraction_verifiable, learned closed loop: rho <= 0.999 verified"


@pytest.mark.parametrize("n", [2, 3, 4, 10])
def test_the_title_lies_inside_the_figure_for_one_to_four_panels(n):
    part = Partition.root(-np.ones(n), np.ones(n))
    part.split(np.array([0]), np.array([0]))
    scaling = StateScaling.from_box(Box([-2.0] * n, [2.0] * n))
    fig = slices_figure(part, np.zeros(n), scaling, [f"x{i}" for i in range(n)], TITLE)
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent()
    width, height = fig.canvas.get_width_height()
    assert 0 <= box.x0 and box.x1 <= width and box.y1 <= height, (box, width, height)
    # and above the panels, not over them
    assert all(box.y0 >= ax.get_window_extent().y1 for ax in fig.axes)
    plt.close(fig)
