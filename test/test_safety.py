"""Device-safety filter: NaN rejection, clamps, rate limit, watchdog ramps, emergency stop."""
import math

import numpy as np
import pytest

from haptic_bridge.safety import SafetyConfigError, SafetyFilter, SafetyLimits

DT = 0.001  # s, a 1 kHz device
ZERO = np.zeros(3)


def _run(filt, force, t0, t1, torque=ZERO, feedback=True, pose=True, engaged=True):
    """Drive the filter at 1 kHz from t0 to t1 (s); returns times and output forces (k, 3)."""
    times, out = [], []
    for t in np.arange(t0, t1, DT):
        if feedback:
            filt.set_feedback(np.asarray(force, float), np.asarray(torque, float), t)
        if pose:
            filt.note_pose(t)
        times.append(t)
        out.append(filt.output(t, engaged=engaged)[0].copy())
    return np.array(times), np.array(out)


def test_output_follows_a_feasible_target_exactly():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1000.0))
    _, out = _run(filt, [0.3, -0.2, 0.5], 0.0, 0.05)
    np.testing.assert_allclose(out[-1], [0.3, -0.2, 0.5])


def test_peak_clamp_keeps_direction():
    filt = SafetyFilter(SafetyLimits(peak_force=3.3, continuous_force=0.0, max_force_rate=1e5))
    _, out = _run(filt, [30.0, 0.0, 40.0], 0.0, 0.05)
    assert np.linalg.norm(out, axis=1).max() == pytest.approx(3.3)
    np.testing.assert_allclose(out[-1], [3.3 * 0.6, 0.0, 3.3 * 0.8])


def test_rate_limit_holds_and_ramps_linearly():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=100.0))
    times, out = _run(filt, [0.0, 0.0, 3.0], 0.0, 0.05)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.max() <= 100.0 * DT + 1e-12
    # 3 N at 100 N/s takes 30 ms
    assert np.linalg.norm(out[int(0.015 / DT)]) == pytest.approx(1.5, abs=0.11)
    np.testing.assert_allclose(out[-1], [0.0, 0.0, 3.0])


def test_force_comes_back_at_the_rate_limit_after_a_pause():
    limits = SafetyLimits(continuous_force=0.0, max_force_rate=10.0, max_output_interval=0.01)
    filt = SafetyFilter(limits)
    filt.output(0.0)
    filt.set_feedback(np.array([0.0, 0.0, 3.0]), ZERO, 5.0)    # 5 s later, poses and feedback
    filt.note_pose(5.0)
    assert np.linalg.norm(filt.output(5.0)[0]) == pytest.approx(10.0 * 0.01)


def test_nan_and_inf_feedback_are_refused_and_the_last_target_stays():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e4))
    _run(filt, [0.0, 1.0, 0.0], 0.0, 0.01)
    assert not filt.set_feedback(np.array([math.nan, 0.0, 0.0]), ZERO, 0.0105)
    assert not filt.set_feedback(np.array([0.0, math.inf, 0.0]), ZERO, 0.0106)
    assert not filt.set_feedback(ZERO, np.array([0.0, 0.0, -math.inf]), 0.0107)
    assert filt.rejected == 3
    filt.note_pose(0.011)
    force, torque = filt.output(0.011)
    np.testing.assert_allclose(force, [0.0, 1.0, 0.0])
    assert np.isfinite(torque).all()


def test_stale_feedback_ramps_to_zero_within_timeout_plus_ramp():
    limits = SafetyLimits(peak_force=3.3, continuous_force=0.0, max_force_rate=10.0,
                          feedback_timeout=0.05, stale_ramp_time=0.02)
    filt = SafetyFilter(limits)
    _run(filt, [0.0, 0.0, 2.0], 0.0, 0.5)                      # steady 2 N
    times, out = _run(filt, None, 0.5, 0.7, feedback=False)    # feedback stops at t = 0.5
    magnitude = np.linalg.norm(out, axis=1)
    assert magnitude[times < 0.5 + limits.feedback_timeout - DT].min() == pytest.approx(2.0)
    zero_at = times[np.argmax(magnitude == 0.0)]
    assert magnitude[-1] == 0.0
    assert zero_at <= 0.5 + limits.feedback_timeout + limits.stale_ramp_time + 2 * DT
    # a ramp, not a step: no change larger than peak / ramp time per sample
    assert np.abs(np.diff(magnitude)).max() <= 3.3 / 0.02 * DT + 1e-9


def test_stale_device_poses_ramp_to_zero():
    limits = SafetyLimits(continuous_force=0.0, pose_timeout=0.03, stale_ramp_time=0.01)
    filt = SafetyFilter(limits)
    _run(filt, [1.0, 0.0, 0.0], 0.0, 0.2)
    times, out = _run(filt, [1.0, 0.0, 0.0], 0.2, 0.3, pose=False)
    magnitude = np.linalg.norm(out, axis=1)
    assert magnitude[-1] == 0.0
    assert times[np.argmax(magnitude == 0.0)] <= 0.2 + 0.03 + 0.01 + 2 * DT
    # poses come back: the force returns at the rate limit
    _, out = _run(filt, [1.0, 0.0, 0.0], 0.3, 0.35)
    np.testing.assert_allclose(out[-1], [1.0, 0.0, 0.0])


def test_ramp_starts_when_inputs_go_stale_not_at_the_previous_output():
    # device poses stop at t = 0.1 and the next output is computed 60 ms later (a watchdog):
    # the ramp has run only 10 ms since the 50 ms timeout, so the force has not dropped to zero
    limits = SafetyLimits(peak_force=3.3, continuous_force=0.0, max_force_rate=100.0,
                          pose_timeout=0.05, stale_ramp_time=0.02, max_output_interval=0.1)
    filt = SafetyFilter(limits)
    _run(filt, [0.0, 0.0, 3.0], 0.0, 0.1)
    force, _ = filt.output(0.16)
    assert np.linalg.norm(force) == pytest.approx(3.0 - 3.3 / 0.02 * (0.16 - 0.099 - 0.05),
                                                  abs=1e-6)
    assert not filt.output(0.2)[0].any()


def test_no_feedback_ever_means_zero():
    filt = SafetyFilter(SafetyLimits())
    _, out = _run(filt, None, 0.0, 0.05, feedback=False)
    assert not out.any()


def test_continuous_limit_allows_short_peaks_only():
    limits = SafetyLimits(peak_force=3.3, continuous_force=0.88, continuous_window=1.0,
                          max_force_rate=1e4)
    filt = SafetyFilter(limits)
    times, out = _run(filt, [0.0, 3.0, 0.0], 0.0, 3.0)
    magnitude = np.linalg.norm(out, axis=1)
    assert magnitude[times < 0.05].max() == pytest.approx(3.0)     # a short press gets 3 N
    assert magnitude[-500:].max() <= 0.88 + 1e-9                    # a long one falls to 0.88 N
    rms_tail = math.sqrt(np.mean(magnitude[-1000:] ** 2))
    assert rms_tail <= 0.88 + 1e-9


def test_disengaged_clutch_ramps_to_zero_at_the_rate_limit():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=50.0))
    _run(filt, [0.0, 0.0, 1.0], 0.0, 0.1)
    _, out = _run(filt, [0.0, 0.0, 1.0], 0.1, 0.2, engaged=False)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.max() <= 50.0 * DT + 1e-12
    assert not out[-1].any()


def test_torque_is_zero_unless_allowed_and_clamped():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))
    _run(filt, ZERO, 0.0, 0.05, torque=[0.0, 0.0, 1.0])
    assert not filt.torque.any()
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, peak_torque=0.1, max_torque_rate=100.0))
    _run(filt, ZERO, 0.0, 0.05, torque=[0.0, 0.0, 1.0])
    np.testing.assert_allclose(filt.torque, [0.0, 0.0, 0.1])


def test_emergency_stop_zeroes_at_once_until_reset():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=20.0))
    _run(filt, [0.0, 0.0, 2.0], 0.0, 0.2)
    filt.emergency_stop()
    _, out = _run(filt, [0.0, 0.0, 2.0], 0.2, 0.3)
    assert not out.any()
    filt.reset()
    _, out = _run(filt, [0.0, 0.0, 2.0], 0.3, 0.4)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert steps.max() <= 20.0 * DT + 1e-12          # back from zero at the rate limit
    np.testing.assert_allclose(out[-1], [0.0, 0.0, 2.0])


def test_time_going_back_changes_nothing():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=10.0))
    _run(filt, [0.0, 0.0, 1.0], 0.0, 0.05)
    before = filt.force.copy()
    filt.set_feedback(np.array([0.0, 0.0, 1.0]), ZERO, 0.01)
    filt.note_pose(0.01)
    np.testing.assert_array_equal(filt.output(0.01)[0], before)


@pytest.mark.parametrize('kwargs', [
    {'peak_force': 0.0}, {'peak_force': math.nan}, {'max_force_rate': -1.0},
    {'continuous_force': 5.0}, {'feedback_timeout': 0.0}, {'peak_torque': -0.1},
    {'max_output_interval': 0.0},
])
def test_bad_limits_are_refused(kwargs):
    with pytest.raises(SafetyConfigError):
        SafetyLimits(**kwargs)
