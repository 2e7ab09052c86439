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


def _plots_layout(first_x: int, frame: bool = True) -> np.ndarray:
    """The screenshot layout (three plots, full width): each plot's frame line from x=30 to x=950 (its time
    axis), legend dots, and a curve from ``first_x`` to the cursor at the frame's right end."""
    from magrehab.viz.blueprint import SCREENSHOT_ROW_SHARES

    w, h = 960, 600
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    for x0, y0, _x1, y1 in plot_boxes(w, h, SCREENSHOT_ROW_SHARES, 1.0, 0).values():
        if frame:
            img[y0, 30:951] = (239, 239, 239)
        for k, c in enumerate((SENSOR, SENSORLESS, FUSED)):
            img[y0 + 20 + 20 * k:y0 + 26 + 20 * k, x0 - AXIS_LEFT_PX + 10:x0 - AXIS_LEFT_PX + 16] = c
        img[(y0 + y1) // 2 + 10, first_x:951] = FUSED
        img[y0 - 4:y1, 953:956] = (38, 38, 38)  # the time cursor: dark, not part of the frame
    return img


def test_the_time_axis_is_the_plot_frame_and_the_curve_length_is_device_time_on_screen() -> None:
    from magrehab.viz.blueprint import SCREENSHOT_ROW_SHARES

    window_s = 46.0  # 920 px of axis: 20 px a second
    checks = check_plots(_plots_layout(first_x=350), window_s, SCREENSHOT_ROW_SHARES, 1.0, 0)
    for c in checks:
        assert c.axis_px == (30, 950), c
        assert abs(c.span_s - 30.0) < 0.1, c  # 600 px from the first sample to the cursor
    # no frame found: the box's width is the scale (as before), the span still from the curve
    no_frame = check_plots(_plots_layout(first_x=350, frame=False), window_s, SCREENSHOT_ROW_SHARES, 1.0, 0)
    assert all(c.axis_px is None and c.span_s > 0 for c in no_frame)


def test_a_curve_reaching_the_legend_has_no_measurable_span() -> None:
    """The window is full (the first sample out of view): the picture's lag cannot be read from it."""
    import math

    from magrehab.viz.blueprint import SCREENSHOT_ROW_SHARES

    checks = check_plots(_plots_layout(first_x=71), 46.0, SCREENSHOT_ROW_SHARES, 1.0, 0)
    assert all(math.isnan(c.span_s) and c.seconds > 30 for c in checks)  # (the legend's band is masked)

