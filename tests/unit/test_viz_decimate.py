"""The live viewer's stream (``magrehab.viz.decimate``): at most 2 points per bucket per series, spikes kept."""

from __future__ import annotations

import math

import numpy as np
from magrehab.app.session_status import SessionStatus
from magrehab.contracts.messages import NO_DEVICE_TIME_US, Event, Sample
from magrehab.viz.decimate import LIVE_BUCKET_US, LIVE_PLOTS, LiveDecimator, live_entity, minmax_decimate
from magrehab.viz.mapping import Batch, Columns, DisplayLimits, RailGeometry, VizMapper

LIMITS = DisplayLimits(critical_offset_m=0.0035, warning_offset_m=0.002, peak_force_n=13.8, prealarm_force_n=9.7)
RAIL = RailGeometry(length_m=0.7, interrupters_m=(0.02, 0.35, 0.68), end_stops_m=(0.02, 0.68), laser_position_m=-0.05)


def _series(n: int, period_us: int, values: np.ndarray) -> Columns:
    seq = np.arange(n, dtype=np.int64)
    return Columns(seq, seq * period_us, {"value": values})


def test_one_sample_spike_at_1khz_survives_and_each_bucket_keeps_at_most_two_points() -> None:
    n = 2000  # 2 s at 1 kHz
    v = np.sin(np.arange(n) / 300.0)
    v[1234] = 5.0  # one sample
    out = minmax_decimate(_series(n, 1000, v))
    assert 5.0 in out.values["value"].tolist()
    buckets = out.device_time_us // LIVE_BUCKET_US
    assert np.bincount(buckets).max() <= 2
    assert len(out.seq) <= 2 * math.ceil(n * 1000 / LIVE_BUCKET_US)  # ≤ 50 points per second
    assert np.all(np.diff(out.device_time_us) > 0)


def test_a_live_plot_is_one_entity_with_every_series_min_and_max_per_bucket() -> None:
    n = 400  # 0.4 s at 1 kHz
    x = np.linspace(0.3, 0.4, n)
    est = np.stack([x, x + 1e-4, x - 1e-4], 1)
    est[77, 1] = -1.0  # a dip in one filter only
    full = Batch(scalars={"/position/x1/encoder": _series(n, 1000, x), "/position/x1/estimate": _series(n, 1000, est)})
    live = LiveDecimator().take(full)
    c = live.scalars[live_entity("/position/x1")]
    width = sum(w for _, w in LIVE_PLOTS["/position/x1"])
    assert c.values["value"].shape == (2 * math.ceil(n * 1000 / LIVE_BUCKET_US), width)
    v = c.values["value"]
    assert v[:, 2].min() == -1.0 and v[:, 0].min() == 0.3 and v[:, 0].max() == 0.4
    assert np.isnan(v[:, 5]).all()  # no truth in this batch: a gap, not made up
    assert "/raw/sample" not in live.raw and not live.raw


def test_a_series_missing_from_a_bucket_holds_its_last_value_for_half_a_second_then_gaps() -> None:
    d = LiveDecimator()
    d.take(Batch(scalars={"/offset/limits": _series(1, 1000, np.asarray([[1.0, -1.0, 0.5, -0.5]])),
                          "/offset/estimate": _series(1, 1000, np.zeros((1, 5)))}))
    later = Columns(np.asarray([300]), np.asarray([300_000]), {"value": np.zeros((1, 5))})
    v = d.take(Batch(scalars={"/offset/estimate": later})).scalars[live_entity("/offset")].values["value"]
    assert v[0, 6:].tolist() == [1.0, -1.0, 0.5, -0.5]  # held
    much_later = Columns(np.asarray([900]), np.asarray([900_000]), {"value": np.zeros((1, 5))})
    v = d.take(Batch(scalars={"/offset/estimate": much_later})).scalars[live_entity("/offset")].values["value"]
    assert np.isnan(v[0, 6:]).all()


def test_events_go_live_at_once_and_the_recording_batch_keeps_every_sample() -> None:
    m = VizMapper(LIMITS, RAIL)
    for i in range(100):
        m.on_sample(Sample(seq=i, device_time_us=1000 * i, host_rx_ns=i, x1_m=0.3, encoder_counts=i, laser_range_m=0.3,
                           laser_status=0, laser_valid=True, laser_seq=i, interrupters=0, motor_force_n=0.0, flags=1,
                           command_seq=i))
    assert not m.urgent
    m.on_event(Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=1, source="supervisor", kind="transition",
                     level="warning", text="detached", data={"trigger": "detached", "to": "recovering"}))
    assert m.urgent  # the node sends now, not at the next tick
    full = m.take()
    assert len(full.raw["/raw/sample"].seq) == 100
    assert full.scalars["/offset/detached"].values["value"].tolist() == [LIMITS.critical_offset_m]
    live = LiveDecimator().take(full)
    assert live.texts["/events"].text and "/offset/detached" in live.scalars and len(live.rail) <= 1


def test_the_status_panel_shows_the_viewer_lag_from_the_viz_node_status() -> None:
    st = SessionStatus(session="s", expected_nodes=("viz",))
    assert st.viewer_lag_text() == "-"
    st.on_event(Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=1, source="viz", kind="node_status", level="info",
                      text="", data={"viewer_lag_ms": 1234}))
    assert st.viewer_lag_text() == "1.23 s" and "viewer lag 1.23 s" in st.line(0.0)
