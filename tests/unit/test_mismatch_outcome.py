"""How one true detachment counts against the bar (app/mismatch_figures.outcome) and where its fault comes from
(app/metrics.match_detachments): pure."""

from magrehab.app.metrics import match_detachments
from magrehab.app.mismatch_figures import outcome


def _row(detected_s, fault_s, blocked, true_s=10.0):
    return {"true_s": true_s, "detected_s": detected_s, "laser_blocked": blocked, "fault_s": fault_s}


def test_a_timely_confirmation_counts_whatever_the_fault() -> None:
    assert outcome(_row(10.05, None, False)) == "confirmed_in_budget"
    assert outcome(_row(10.02, 10.5, True)) == "confirmed_in_budget"


def test_a_fault_in_time_is_safe_only_with_the_laser_blocked() -> None:
    assert outcome(_row(10.3, 10.04, True)) == "safe_fault"  # confirmed late, but the motor stopped in time
    assert outcome(_row(None, 9.98, True)) == "safe_fault"
    assert outcome(_row(10.3, 10.04, False)) == "late"  # the laser saw it: the confirmation itself was late
    assert outcome(_row(None, 10.2, True)) == "missed"  # a fault, but too late to count as the stop
    assert outcome(_row(None, None, True)) == "missed"


def test_each_episode_gets_the_first_fault_in_its_window() -> None:
    out = match_detachments([[10.0, 10.4, True, 0.01], [20.0, 20.2, False, 0.01]], [10.3], [11.0],
                            faults_s=[5.0, 10.6, 10.01, 30.0])
    first, second = out["detachments"]
    assert first["fault_s"] == 10.01 and first["detected_s"] == 10.3
    assert second["fault_s"] is None and second["detected_s"] is None
    assert match_detachments([[1.0, 1.1, False, 0.01]], [], [])["detachments"][0]["fault_s"] is None


def test_a_crossing_after_a_declared_reattachment_is_a_new_detachment() -> None:
    from magrehab.app.metrics import CoupledTracker

    def episodes(reattachments_s):
        tracker = CoupledTracker(0.0035, reattachments_s=list(reattachments_s))
        for i in range(300):  # apart 1.0-1.2 s and again 1.8-1.9 s: within COUPLED_SETTLE_S of each other
            t = i * 0.01
            tracker.step(t, 0.01 if 1.0 <= t < 1.2 or 1.8 <= t < 1.9 else 0.0, False)
        return [round(e[0], 2) for e in tracker.episodes]

    assert episodes([]) == [1.0]  # recaptured and swinging back over the magnet: the same one
    assert episodes([1.5]) == [1.0, 1.8]  # re-attached, then parted again: two


def test_a_fault_still_latched_at_the_crossing_is_its_fault() -> None:
    """The motor stopped before the magnets parted (laser blind, the force near the limit): the safe outcome."""
    eps = [[10.0, 10.4, True, 0.01]]
    held = match_detachments(eps, [], [], faults_s=[9.5], fault_spans_s=[(9.5, float("inf"))])
    assert held["detachments"][0]["fault_s"] == 9.5 and outcome(held["detachments"][0]) == "safe_fault"
    left = match_detachments(eps, [], [], faults_s=[9.5], fault_spans_s=[(9.5, 9.8)])  # reset before it
    assert left["detachments"][0]["fault_s"] is None


def test_each_detachment_reports_how_deep_past_the_critical_offset_it_went() -> None:
    """A graze (0.2 mm past and back) and a parting (6 cm) are both detachments; ``depth_mm`` tells them apart."""
    from magrehab.app.metrics import CoupledTracker

    tracker = CoupledTracker(0.0035)
    for i in range(600):
        t = i * 0.01
        graze = 0.0035 + 0.0002 * max(0.0, 1 - abs(t - 1.05) / 0.05) if 1.0 <= t < 1.1 else 0.0
        parting = 0.0035 + 0.06 * (t - 4.0) if 4.0 <= t < 5.0 else 0.0
        tracker.step(t, -(graze or parting), False)
    rows = match_detachments(tracker.episodes, [4.02], [])["detachments"]
    assert [round(r["true_s"], 2) for r in rows] == [1.0, 4.0]
    assert 0.15 <= rows[0]["depth_mm"] <= 0.2 + 1e-9 and rows[0]["detected_s"] is None
    assert rows[1]["depth_mm"] > 55.0 and rows[1]["detected_s"] == 4.02
    assert match_detachments([[1.0, 1.1, False, 2.5e-4]], [], [])["detachments"][0]["depth_mm"] == 0.25
