"""Device-safety filter: rejection (NaN, overflow, stamps), clamps, rate limit in device time,
oscillation limit, watchdog ramps, emergency stop."""
import math

import numpy as np
import pytest
from support import swings

from haptic_bridge.safety import SafetyConfigError, SafetyFilter, SafetyLimits

DT = 0.001  # s, a 1 kHz device
ZERO = np.zeros(3)


def _stamp(t: float) -> int:
    """ns, the stamp of the device pose of time t (s): the device clock is the filter's."""
    return round(t * 1e9)


def _run(filt, force, t0, t1, torque=ZERO, feedback=True, pose=True, engaged=True):
    """Drive the filter at 1 kHz from t0 to t1 (s); returns times and output forces (k, 3).

    Each feedback answers the latest pose: stamped like it (the pose of t0 - DT if pose is False).
    """
    times, out = [], []
    for t in np.arange(t0, t1, DT):
        if pose:
            filt.note_pose(t, _stamp(t))
        if feedback:
            filt.set_feedback(np.asarray(force, float), np.asarray(torque, float), t,
                              _stamp(t if pose else t0 - DT))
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
    filt.note_pose(0.0, _stamp(0.0))
    filt.output(0.0)
    filt.note_pose(5.0, _stamp(5.0))                           # 5 s later, poses and feedback
    filt.set_feedback(np.array([0.0, 0.0, 3.0]), ZERO, 5.0, _stamp(5.0))
    assert np.linalg.norm(filt.output(5.0)[0]) == pytest.approx(10.0 * 0.01)


def test_nan_and_inf_feedback_are_refused_and_the_last_target_stays():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e4))
    _run(filt, [0.0, 1.0, 0.0], 0.0, 0.01)
    for force, torque in (([math.nan, 0.0, 0.0], ZERO), ([0.0, math.inf, 0.0], ZERO),
                          (ZERO, [0.0, 0.0, -math.inf])):
        assert 'NaN/Inf' in filt.set_feedback(np.array(force), np.array(torque), 0.0105,
                                              _stamp(0.009))
    assert filt.rejected == 3
    filt.note_pose(0.011, _stamp(0.011))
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
    filt.note_pose(0.01, _stamp(0.049))
    filt.set_feedback(np.array([0.0, 0.0, 1.0]), ZERO, 0.01, _stamp(0.049))
    np.testing.assert_array_equal(filt.output(0.01)[0], before)


@pytest.mark.parametrize('kwargs', [
    {'peak_force': 0.0}, {'peak_force': math.nan}, {'max_force_rate': -1.0},
    {'continuous_force': 5.0}, {'feedback_timeout': 0.0}, {'peak_torque': -0.1},
    {'max_output_interval': 0.0}, {'force_travel': 0.0}, {'force_travel_rate': -1.0},
])
def test_bad_limits_are_refused(kwargs):
    with pytest.raises(SafetyConfigError):
        SafetyLimits(**kwargs)


def test_ramp_to_zero_keeps_its_rate_however_seldom_the_output_is_computed():
    # a slow caller (a watchdog tick long after the previous output): the ramp to zero is not
    # slowed by max_output_interval (10 ms), it falls at peak / stale_ramp_time in real time
    limits = SafetyLimits(peak_force=3.3, continuous_force=0.0, max_force_rate=20.0,
                          pose_timeout=0.05, stale_ramp_time=0.1)
    filt = SafetyFilter(limits)
    _run(filt, [0.0, 0.0, 1.5], 0.0, 0.1)                      # last pose at 0.099 s
    np.testing.assert_allclose(filt.force, [0.0, 0.0, 1.5])
    stale_since = 0.099 + 0.05
    force, _ = filt.output(stale_since + 0.03)                 # 80 ms after the previous output
    assert np.linalg.norm(force) == pytest.approx(1.5 - 3.3 / 0.1 * 0.03, abs=1e-9)
    assert not filt.output(stale_since + 0.05)[0].any()        # 1.5 N take 45 ms at 33 N/s


def test_clutch_ramp_keeps_the_rate_limit_in_real_time_when_poses_are_slow():
    # a 20 Hz device with the clutch held: the force falls at max_force_rate per second
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=10.0))
    _run(filt, [0.0, 0.0, 1.0], 0.0, 0.2)
    magnitudes = []
    for t in (0.25, 0.28):
        filt.note_pose(t, _stamp(t))
        filt.set_feedback(np.array([0.0, 0.0, 1.0]), ZERO, t, _stamp(t))
        magnitudes.append(np.linalg.norm(filt.output(t, engaged=False)[0]))
    np.testing.assert_allclose(magnitudes, [1.0 - 10.0 * 0.051, 1.0 - 10.0 * 0.081])


def test_huge_finite_feedback_is_clamped_in_its_direction():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e5, peak_torque=0.1,
                                     max_torque_rate=1e3))
    _run(filt, [3e200, 0.0, -4e200], 0.0, 0.05, torque=[1e308, 1e308, 1e308])
    np.testing.assert_allclose(filt.force, [3.3 * 0.6, 0.0, -3.3 * 0.8])
    np.testing.assert_allclose(filt.torque, np.full(3, 0.1 / math.sqrt(3)))


def test_feedback_whose_magnitude_overflows_is_refused():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e4))
    _run(filt, [0.0, 1.0, 0.0], 0.0, 0.01)
    # |F| = 2.1e308 is beyond the largest float64 (1.8e308); every component is finite
    assert 'float64 range' in filt.set_feedback(np.array([1.5e308, -1.5e308, 0.0]), ZERO,
                                                0.0105, _stamp(0.009))
    assert 'float64 range' in filt.set_feedback(ZERO, np.array([0.0, 1.5e308, 1.5e308]), 0.0106,
                                                _stamp(0.009))
    assert filt.rejected == 2
    filt.note_pose(0.011, _stamp(0.011))
    np.testing.assert_allclose(filt.output(0.011)[0], [0.0, 1.0, 0.0])


def test_feedback_stamped_outside_the_recent_poses_is_refused():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e4,
                                     feedback_timeout=0.05))
    force = np.array([0.0, 0.0, 1.0])
    assert 'no device pose' in filt.set_feedback(force, ZERO, 0.0, 0)       # none noted yet
    _run(filt, [0.0, 0.0, 0.5], 0.0, 0.2)                      # poses 0 ... 0.199 s
    hour = 3600 * 10 ** 9
    for stamp in (_stamp(0.199) - hour,                         # a replayed recording
                  _stamp(0.149) - 1,                            # older than feedback_timeout
                  _stamp(0.199) + 1, 0):                        # never sent; unstamped
        assert filt.set_feedback(3 * force, ZERO, 0.1995, stamp) is not None, stamp
    assert filt.rejected == 5
    filt.note_pose(0.2, _stamp(0.2))
    np.testing.assert_allclose(filt.output(0.2)[0], [0.0, 0.0, 0.5])   # the target stayed
    for stamp in (_stamp(0.151), _stamp(0.1805), _stamp(0.2)):   # within the recent poses
        assert filt.set_feedback(force, ZERO, 0.2, stamp) is None
    filt.note_pose(0.201, _stamp(0.201))
    np.testing.assert_allclose(filt.output(0.201)[0], [0.0, 0.0, 1.0])


def test_a_stamp_that_goes_back_starts_a_new_timeline():
    # a restarted driver: its stamps start again from 0; feedback of the old timeline is refused
    # although its poses are younger than feedback_timeout, that of the new one is accepted
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0, max_force_rate=1e4,
                                     feedback_timeout=0.5))
    _run(filt, [0.0, 0.0, 0.5], 1.0, 1.1)
    filt.note_pose(1.2, 1000)
    assert 'after the latest' in filt.set_feedback(np.ones(3), ZERO, 1.2, _stamp(1.05))
    assert filt.set_feedback(np.ones(3), ZERO, 1.2, 1000) is None


# --- rate limit in device time, oscillation limit ------------------------------------------------

def _bridge_clock(kind: str, stamps: np.ndarray) -> np.ndarray:
    """s, when the bridge handles the poses of ``stamps`` (s, device clock): 'even', 0.3 ms
    after each; 'batches' of ten at the end of each 10 ms; 'late', 0 to 20 ms late at random,
    in order; 'fast', ten times faster than the stamps (stamps running ahead of real time)."""
    if kind == 'even':
        return stamps + 0.0003
    if kind == 'batches':
        return (np.floor(stamps / 0.01 + 1e-9) + 1) * 0.01
    if kind == 'fast':
        return stamps / 10
    late = stamps + np.random.default_rng(7).uniform(0.0, 0.02, len(stamps))
    return np.maximum.accumulate(late)


def _render(filt, feedback, seconds, clock='even', t0=0.0):
    """A 1 kHz device for ``seconds`` from ``t0`` (s, its stamps), handled on the bridge clock
    ``clock``, each pose answered by the feedback ``feedback(t)`` ((3,) N at device time t, s);
    returns the device times (k,) s and the output forces (k, 3) N."""
    stamps = t0 + np.arange(round(seconds / DT)) * DT
    out = []
    for t, now in zip(stamps, _bridge_clock(clock, stamps)):
        filt.note_pose(now, _stamp(t))
        filt.set_feedback(np.asarray(feedback(t), float), ZERO, now, _stamp(t))
        out.append(filt.output(now)[0].copy())
    return stamps, np.array(out)


def _alternating(half_period: float, amplitude: float = 50.0):
    """Feedback of +-amplitude N along z, changing sign every half_period s of device time."""
    return lambda t: [0.0, 0.0, amplitude if int(t / half_period + 1e-6) % 2 == 0 else -amplitude]


def test_the_rate_limit_runs_on_the_device_stamps():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))        # 200 N/s, 2 ms cap
    times, out = _render(filt, lambda t: [0.0, 0.0, 3.0], 0.04)
    np.testing.assert_allclose(out[:, 2], np.minimum(200.0 * times, 3.0), atol=1e-12)
    # a stamp an hour later opens the limit by one cap of device time only: 0.4 N
    stamp = _stamp(times[-1] + 3600.0)
    filt.note_pose(0.05, stamp)
    filt.set_feedback(np.array([0.0, 0.0, -3.0]), ZERO, 0.05, stamp)
    assert filt.output(0.05)[0][2] == pytest.approx(3.0 - 200.0 * 0.002)
    # no new pose (the bridge answering a refused one): no step at all, 10 ms later or not
    assert filt.output(0.06)[0][2] == pytest.approx(3.0 - 200.0 * 0.002)


@pytest.mark.parametrize('clock', ['batches', 'late', 'fast'])
def test_the_rate_limit_holds_whatever_the_bridge_scheduling(clock):
    # each command steps at most max_force_rate times the 1 ms between the stamps of the poses
    # it answers, and over any stretch of the bridge's clock the force moves at most
    # max_force_rate times it plus the 2 ms cap: a batch handled at once moves 0.4 N in all,
    # stamps that run ahead of real time gain nothing (the bridge's clock alone gave the first
    # command after each gap of a batch or a late executor 2 N)
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))
    stamps = np.arange(300) * DT
    now = _bridge_clock(clock, stamps)
    _, out = _render(filt, lambda t: [0.0, 0.0, 3.0 if t < 0.2 else -3.0], 0.3, clock)
    steps = np.abs(np.diff(np.concatenate(([0.0], out[:, 2]))))
    assert steps.max() <= 200.0 * DT + 1e-12
    moved = np.cumsum(steps)
    later = np.triu(np.ones((len(now), len(now)), dtype=bool))        # pairs i <= j
    allowed = 200.0 * (now[None, :] - now[:, None] + 0.002) + 1e-9
    assert np.all((moved[None, :] - moved[:, None] <= allowed) | ~later)
    assert (out[:, 2] >= 3.0).any()                        # and it got there


# swing bound of rule 6 in steady state: force_travel * (exp(half_period / time constant) - 1)
TRAVEL, TRAVEL_RATE = SafetyLimits().force_travel, SafetyLimits().force_travel_rate


@pytest.mark.parametrize('half_period', [0.001, 0.01, 0.05])   # every message, 50 Hz, 10 Hz
def test_an_alternating_simulator_is_held_by_the_oscillation_limit(half_period):
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))
    times, out = _render(filt, _alternating(half_period), 3.0)
    assert np.linalg.norm(out, axis=1).max() <= 3.3 + 1e-12
    assert np.linalg.norm(np.diff(out, axis=0), axis=1).max() <= 200.0 * DT + 1e-12
    # after the first second the travel is used: each swing (a half period) is at most the
    # force_travel_rate's share of it, 1.05 N at 10 Hz, 0.2 N at 50 Hz, 0.02 N every message
    # (without the limit: 6.6 N, 2 N and 0.2 N)
    steady = swings(out[times >= 1.0, 2])[1:-1]         # whole swings
    bound = TRAVEL * math.expm1(half_period * TRAVEL_RATE / TRAVEL)
    assert len(steady) >= 1.9 / (2 * half_period) - 2
    assert steady.max() <= bound + 1e-9
    assert steady.min() >= 0.9 * bound                 # the limit, not the rate, holds them


def test_a_press_and_a_hard_tap_are_not_changed_by_the_oscillation_limit():
    def press(t):        # a 2.5 N half-cosine press over 1 s, held 1 s, released over 1 s,
        if t < 3.0:      # then a tap on a hard surface: 3 N at once for 0.2 s
            return [0.0, 0.0, 2.5 * (1.0 - math.cos(math.pi * min(t, 3.0 - t, 1.0))) / 2.0]
        return [0.0, 0.0, 3.0 if 3.5 <= t < 3.7 else 0.0]
    limited = SafetyFilter(SafetyLimits(continuous_force=0.0))
    free = SafetyFilter(SafetyLimits(continuous_force=0.0, force_travel_rate=1e5))
    times, out = _render(limited, press, 4.0)
    _, reference = _render(free, press, 4.0)
    np.testing.assert_array_equal(out, reference)
    z = out[:, 2]
    np.testing.assert_allclose(z[1:3000], [press(t)[2] for t in times[1:3000]], atol=1e-12)
    tap = z[(times >= 3.5) & (times < 3.7)]
    np.testing.assert_allclose(tap[:16], np.minimum(200.0 * DT * np.arange(1, 17), 3.0))


def test_the_oscillation_limit_never_holds_back_a_fall_to_zero():
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))
    _render(filt, _alternating(0.05), 2.0)                     # the travel is used
    start = filt.force[2]
    assert abs(start) > 0.2
    times, out = _render(filt, lambda t: ZERO, 0.05, t0=2.0)   # out of contact
    expected = np.sign(start) * np.maximum(abs(start) - 200.0 * DT * np.arange(1, 51), 0.0)
    np.testing.assert_allclose(out[:, 2], expected, atol=1e-12)
    # clutch held: to zero at the rate limit too
    _render(filt, _alternating(0.05), 2.0, t0=2.05)           # the last handled at 4.0493 s
    start = filt.force[2]
    filt.note_pose(4.0503, _stamp(4.05))
    assert abs(filt.output(4.0503, engaged=False)[0][2]) == pytest.approx(
        max(abs(start) - 200.0 * 0.001, 0.0))
