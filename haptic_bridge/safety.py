"""The device-safety filter: what may be sent to a haptic device, whatever the simulation says.

Pure numpy, no ROS, no clock: every call takes the time ``now`` (s, any monotonic origin) and
device poses their stamps (int ns, device clock). Device frame, N and N m. Rules, in order (the
reasons: docs/workstation.md, "The safety filter"):

1. Rejection: a feedback wrench is refused (``set_feedback`` returns why; the previous target
   stays, and it is no fresh feedback) if its force or torque magnitude is not a finite float64,
   or its stamp lies outside the stamps of the device poses noted in the last
   ``feedback_timeout`` (the simulator stamps feedback like the tool pose it answers): replayed
   feedback, or feedback answering no recent pose. A noted stamp earlier than the previous one
   (a restarted driver) forgets the earlier stamps.
2. Staleness: with no accepted feedback for ``feedback_timeout`` or no device pose for
   ``pose_timeout``, the target is zero and the output ramps down at least at ``peak_force /
   stale_ramp_time`` (``peak_torque``), counted from when the input went stale, on the bridge's
   clock: any output ``timeout + stale_ramp_time`` after the last fresh input is zero.
3. Disengaged (the clutch is held): the target is zero; the output ramps at the rate limit.
4. Magnitude: the target is clamped to ``peak_force`` (``peak_torque``), and to
   ``continuous_force`` while the RMS output force over ``continuous_window`` (real time: each
   output counts for as long as the device held it) exceeds it.
5. Rate: toward the target by at most ``max_force_rate * dt`` (``max_torque_rate``), dt in
   device time: the difference of the stamps of the poses this output and the previous one
   answer (the latest noted pose), at most ``max_output_interval``, and never running ahead of
   the bridge's clock by more than ``max_output_interval``; 0 if the stamp did not advance (no
   new pose) and for the first output. Toward zero while stale or disengaged, dt is the
   bridge's time since the previous output, not capped.
6. Oscillation: the force's travel (the sum of the output's |dF|, decaying with the time constant
   ``force_travel / force_travel_rate`` of device time) is held to ``force_travel``: a step
   toward a non-zero target is cut to what is left. A press or a release moves at the rate
   limit; a force that keeps changing moves at ``force_travel_rate`` on average. Steps toward a
   zero target count but are not cut.
7. The output itself never exceeds ``peak_force`` / ``peak_torque``.
8. Emergency stop: the output is exactly zero, at once, until ``reset``.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from soft_tissue_sim.errors import InputError

from .checks import check_number

_ZERO = np.zeros(3)


class SafetyConfigError(InputError):
    """Safety limits that cannot be used; the message names the limit."""


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the device and the watchdog (defaults: a Geomagic Touch, 3-DoF force).

    peak_force : N, > 0; continuous_force : N, 0 = no continuous limit; continuous_window : s
    max_force_rate : N/s, > 0
    peak_torque : N m, >= 0 (0: torque always zero); max_torque_rate : N m/s, > 0
    feedback_timeout, pose_timeout : s, > 0; stale_ramp_time : s, > 0
    max_output_interval : s, > 0, the longest device time one output step toward a non-zero
        target is granted, and how far the device time granted may run ahead of ``now`` (rule 5)
    force_travel : N, > 0; force_travel_rate : N/s, > 0 (rule 6)
    """

    peak_force: float = 3.3
    continuous_force: float = 0.88
    continuous_window: float = 30.0
    max_force_rate: float = 200.0
    peak_torque: float = 0.0
    max_torque_rate: float = 1.0
    feedback_timeout: float = 0.05
    pose_timeout: float = 0.05
    stale_ramp_time: float = 0.02
    max_output_interval: float = 0.002
    force_travel: float = 10.0
    force_travel_rate: float = 20.0

    def __post_init__(self) -> None:
        for name in ('peak_force', 'continuous_window', 'max_force_rate', 'max_torque_rate',
                     'feedback_timeout', 'pose_timeout', 'stale_ramp_time',
                     'max_output_interval', 'force_travel', 'force_travel_rate',
                     'continuous_force', 'peak_torque'):
            check_number(SafetyConfigError, f'safety limit {name}', getattr(self, name),
                         positive=name not in ('continuous_force', 'peak_torque'))
        if self.continuous_force > self.peak_force:
            raise SafetyConfigError(f'continuous_force {self.continuous_force} N exceeds '
                                    f'peak_force {self.peak_force} N')


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a (3,) vector without overflow of the squares (inf only beyond the
    float64 range; NaN if a component is NaN)."""
    return math.hypot(*v)


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    norm = _norm(v)
    return v * (limit / norm) if norm > limit else v


def _toward(current: np.ndarray, target: np.ndarray, max_change: float) -> np.ndarray:
    step = target - current
    norm = _norm(step)
    return target.copy() if norm <= max_change else current + step * (max_change / norm)


class SafetyFilter:
    """Stateful filter of the rules in the module docstring; one per device."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.force = _ZERO.copy()           # (3,) N, last output
        self.torque = _ZERO.copy()          # (3,) N m, last output
        self.stopped = False                # emergency stop latched
        self.rejected = 0                   # feedback wrenches refused (rule 1)
        self.mean_square_force = 0.0        # N^2, exponential average of |output|^2
        self.travel = 0.0                   # N, decaying sum of the output's |dF| (rule 6)
        self._target_force = _ZERO.copy()
        self._target_torque = _ZERO.copy()
        self._t_feedback = -math.inf
        self._t_pose = -math.inf
        self._t_output: float | None = None
        self._pose_stamp: int | None = None     # ns, of the latest noted pose
        self._output_stamp: int | None = None   # ns, of the pose the previous output answered
        self._credit = 0.0          # s of device time the bridge's clock allows yet (rule 5)
        # (s noted, ns stamp) of the poses of the last feedback_timeout, stamps non-decreasing
        self._stamps: deque[tuple[float, int]] = deque()

    def set_feedback(self, force: np.ndarray, torque: np.ndarray, now: float,
                     stamp: int) -> str | None:
        """Offer a new target wrench (device frame: force (3,) N, torque (3,) N m) at ``now`` (s),
        stamped ``stamp`` (int ns, the stamp of the tool pose it answers).

        Returns None if accepted; else why it was refused (rule 1), keeping the previous target.
        """
        problem = None
        if not (math.isfinite(_norm(force)) and math.isfinite(_norm(torque))):
            problem = 'with NaN/Inf or a magnitude beyond the float64 range'
        else:
            self._forget_stamps(now)
            window = self.limits.feedback_timeout
            if not self._stamps:
                problem = f'stamped {stamp} ns, with no device pose in the last {window} s'
            elif stamp < self._stamps[0][1]:
                problem = (f'stamped {(self._stamps[0][1] - stamp) / 1e6:.3f} ms before the '
                           f'oldest device pose of the last {window} s')
            elif stamp > self._stamps[-1][1]:
                problem = (f'stamped {(stamp - self._stamps[-1][1]) / 1e6:.3f} ms after the '
                           f'latest device pose')
        if problem is not None:
            self.rejected += 1
            return problem
        self._target_force = np.array(force, dtype=float)
        self._target_torque = np.array(torque, dtype=float)
        self._t_feedback = now
        return None

    def note_pose(self, now: float, stamp: int) -> None:
        """A valid device pose arrived at ``now`` (s) and gave the tool pose stamped ``stamp``
        (int ns): the device is alive, and feedback stamped like it may be accepted (rule 1)."""
        self._t_pose = now
        self._pose_stamp = stamp
        if self._stamps and stamp < self._stamps[-1][1]:
            self._stamps.clear()                 # a new timeline
        self._stamps.append((now, stamp))
        self._forget_stamps(now)

    def _forget_stamps(self, now: float) -> None:
        """Drop the stamps of poses noted more than ``feedback_timeout`` before ``now`` (s)."""
        oldest = now - self.limits.feedback_timeout
        while self._stamps and self._stamps[0][0] < oldest:
            self._stamps.popleft()

    def feedback_age(self, now: float) -> float:
        """s since the last accepted feedback (inf if none yet)."""
        return now - self._t_feedback

    def pose_age(self, now: float) -> float:
        """s since the last valid device pose (inf if none yet)."""
        return now - self._t_pose

    def stale(self, now: float) -> bool:
        """Feedback or device poses are older than their timeouts."""
        return (self.feedback_age(now) > self.limits.feedback_timeout
                or self.pose_age(now) > self.limits.pose_timeout)

    def _stale_since(self) -> float:
        """s, the earliest time at which feedback or device poses became stale."""
        return min(self._t_feedback + self.limits.feedback_timeout,
                   self._t_pose + self.limits.pose_timeout)

    def output(self, now: float, engaged: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The wrench to send at ``now`` (s), answering the latest noted device pose: (force (3,)
        N, torque (3,) N m), device frame.

        engaged : False while the clutch is held (the target is then zero)
        """
        lim = self.limits
        elapsed = 0.0 if self._t_output is None else max(0.0, now - self._t_output)
        self._t_output = now if self._t_output is None else max(now, self._t_output)
        self._credit = min(self._credit + elapsed, lim.max_output_interval)
        dt = self._device_dt()
        # the device held the previous output since it was sent: the RMS runs in real time
        blend = -math.expm1(-elapsed / lim.continuous_window)
        self.mean_square_force += (float(self.force @ self.force)
                                   - self.mean_square_force) * blend
        if self.stopped:
            self.force, self.torque = _ZERO.copy(), _ZERO.copy()
            return self.force, self.torque
        stale = self.stale(now)
        if stale or not engaged:
            target_f, target_t = _ZERO, _ZERO
        else:
            force_limit = lim.peak_force
            if lim.continuous_force > 0 and self.mean_square_force > lim.continuous_force ** 2:
                force_limit = lim.continuous_force
            target_f = _clip_norm(self._target_force, force_limit)
            target_t = _clip_norm(self._target_torque, lim.peak_torque)
        force_rate, torque_rate = lim.max_force_rate, lim.max_torque_rate
        ramp_dt = dt if engaged else elapsed          # toward zero (rule 5): the bridge's time
        if stale:
            force_rate = max(force_rate, lim.peak_force / lim.stale_ramp_time)
            torque_rate = max(torque_rate, lim.peak_torque / lim.stale_ramp_time)
            ramp_dt = min(elapsed, max(0.0, now - self._stale_since()))
        max_step = force_rate * ramp_dt
        kept = self.travel * math.exp(-dt * lim.force_travel_rate / lim.force_travel)
        if target_f.any():                            # rule 6: what is left of the travel
            max_step = min(max_step, max(0.0, lim.force_travel - kept))
        previous = self.force
        self.force = _clip_norm(_toward(previous, target_f, max_step), lim.peak_force)
        self.torque = _clip_norm(_toward(self.torque, target_t, torque_rate * ramp_dt),
                                 lim.peak_torque)
        self.travel = kept + _norm(self.force - previous)
        return self.force, self.torque

    def _device_dt(self) -> float:
        """s of device time since the previous output (rule 5): the advance of the answered
        pose's stamp, at most ``max_output_interval`` and the bridge's time credit (spent
        here); 0 for the first and without a pose."""
        stamp, previous = self._pose_stamp, self._output_stamp
        self._output_stamp = stamp
        if stamp is None or previous is None:
            return 0.0
        dt = min(max(0, stamp - previous) * 1e-9, self.limits.max_output_interval, self._credit)
        self._credit -= dt
        return dt

    def emergency_stop(self) -> None:
        """Zero output at once, latched until :meth:`reset`."""
        self.stopped = True
        self.force, self.torque = _ZERO.copy(), _ZERO.copy()

    def reset(self) -> None:
        """Leave the emergency stop; the output starts again from zero at the rate limit."""
        self.stopped = False
        self.force, self.torque = _ZERO.copy(), _ZERO.copy()
