"""The screenshot check (``magrehab.viz.screenshot_check``): seconds of curve in the plot areas, by pixels."""

from __future__ import annotations

import numpy as np
from magrehab.viz.blueprint import WINDOW_S
from magrehab.viz.screenshot_check import AXIS_LEFT_PX, check_plots, plot_boxes

W, H = 1280, 800
SENSOR, SENSORLESS, FUSED = (30, 120, 220), (160, 60, 200), (20, 160, 80)


def _viewer(curve_fraction: float, legend: bool = True) -> np.ndarray:
    img = np.full((H, W, 3), 255, dtype=np.uint8)
    for x0, y0, x1, y1 in plot_boxes(W, H).values():
        if legend:  # the legend's dots, left of the plot area
            for k, c in enumerate((SENSOR, SENSORLESS, FUSED)):
                img[y0 + 20 + 20 * k:y0 + 26 + 20 * k, x0 - AXIS_LEFT_PX + 10:x0 - AXIS_LEFT_PX + 16] = c
        start = int(x1 - (x1 - x0) * curve_fraction)
        img[(y0 + y1) // 2 + 10, start:x1] = FUSED  # a curve ending at the cursor (the right edge)
        img[y0 + 5, x0:x1] = (230, 230, 230)  # a grid line: not a curve
    return img


def test_a_curve_over_60_percent_of_the_window_is_12_seconds_in_each_plot() -> None:
    checks = check_plots(_viewer(0.6))
    assert [c.name for c in checks] == ["x1", "x2", "offset"]
    for c in checks:
        assert abs(c.seconds - 0.6 * WINDOW_S) < 0.5, c


def test_no_curve_or_no_legend_is_zero_seconds() -> None:
    assert all(c.seconds == 0 for c in check_plots(_viewer(0.0)))
    page = _viewer(0.9, legend=False)  # e.g. the welcome page: dark text where a plot would be, no legend
    page[100:140, 300:900] = 0
    assert all(c.seconds == 0 for c in check_plots(page))


def test_the_screenshot_layout_has_its_three_plots_stacked_full_width() -> None:
    from magrehab.viz.blueprint import SCREENSHOT_ROW_SHARES

    boxes = plot_boxes(W, H, SCREENSHOT_ROW_SHARES, 1.0, 0)
    assert list(boxes) == ["x1", "x2", "offset"]
    assert all(x1 > W * 0.95 for _, _, x1, _ in boxes.values())
    tops = [y0 for _, y0, _, _ in boxes.values()]
    assert tops == sorted(tops) and tops[2] > H / 2
