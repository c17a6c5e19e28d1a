"""The ``virtual_device`` node: a stand-in haptic device, with an optional hand holding the stylus.

It publishes stylus poses at ``rate`` (1 kHz) on ``measured_cp`` (geometry_msgs/PoseStamped,
frame ``device_frame``, best effort, depth 1) along a built-in probing pattern (press, hold,
release onto ``target``, :class:`ProbingPattern`) or, if the ``trajectory`` parameter names a
TRAJ.csv file (the format of ``haptic-anatomy simulate``, read by
:func:`soft_tissue_sim.headless.trajectory.read_trajectory`), along that trajectory taken in the
device frame (:class:`TrajectoryPattern`), and takes the device wrench back on ``servo_cf``
(geometry_msgs/WrenchStamped, device frame).

With ``hand_model`` on, the stylus is not moved along the pattern directly: a hand (mass, spring
and damper, :class:`HandModel`) pulls it toward the pattern's set-point while the device force
pushes it, integrated at the publishing rate: the loop device -> bridge -> simulator -> bridge ->
device is closed, and its stability is exercised without hardware. With it off, the pattern is
played open loop. A hand that its integration cannot hold at ``rate`` (:attr:`HandModel.max_dt`)
is refused at start, naming the parameters and the limit. The pattern runs on the node's own
clock, 1 / ``rate`` a published pose: a loaded machine plays it in more wall time, but the
set-point never jumps between two poses.

Nothing unsafe is published: poses are always finite; a hand state that goes non-finite or
strays more than ``max_deviation`` from the set-point is reset onto the set-point (warned); device
wrenches with NaN/Inf are ignored, larger than ``force_limit`` are clamped.

A dead or hung bridge leaves no force on the stylus, as a real driver must ensure (README,
"Connecting a real device"): with no device command for ``command_timeout`` the applied force
(:attr:`VirtualDevice.applied_force`, what the hand feels) ramps linearly to zero over
``command_ramp_time``, checked at every tick. The subscription also requests ``command_timeout``
as its QoS deadline (the bridge offers ``command_deadline``, shorter): a missed deadline is
counted and warned.

Each ``servo_cf`` reply carries the stamp of the pose it answers (the bridge copies it): the node
counts answered poses and the pose -> wrench round trip, and logs them on shutdown
(:meth:`VirtualDevice.latency_summary`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.event_handler import QoSRequestedDeadlineMissedInfo, SubscriptionEventCallbacks
from rclpy.node import Node

from msgs_util.convert import StampedCodec
from msgs_util.nodes import (STREAM_QOS, WARN_PERIOD_S, Intake, ParameterError, declare,
                             declare_vector, run_node, with_deadline)
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.headless.trajectory import UNITS, Trajectory, read_trajectory

from .checks import check_number

IDENTITY = np.array((0.0, 0.0, 0.0, 1.0))
#: round trips kept for the latency summary (a minute at 1 kHz)
LATENCY_SAMPLES = 60_000


class VirtualDeviceError(InputError):
    """A probing pattern or hand model that cannot be used."""


@dataclass(frozen=True)
class ProbingPattern:
    """Press, hold, release onto a target point, repeated; device frame, metres and seconds.

    target : (3,) m, the point pressed onto
    direction : (3,) the press direction (normalised here; default (0, 0, -1): downward)
    approach : m, the stylus starts and rests this far before the target, against ``direction``
    depth : m, how far beyond the target the press goes
    press_time, hold_time, release_time, rest_time : s, the phases of one cycle
    cycles : number of cycles, 0 = forever; afterwards the stylus rests at the start

    Moves between rest and the deepest point follow a half cosine (zero speed at both ends).
    """

    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    approach: float = 0.02
    depth: float = 0.01
    press_time: float = 1.0
    hold_time: float = 1.0
    release_time: float = 1.0
    rest_time: float = 0.5
    cycles: int = 0

    def __post_init__(self) -> None:
        norm = math.sqrt(sum(c * c for c in self.direction))
        if not norm > 1e-9:
            raise VirtualDeviceError(f'press direction {self.direction} has no length')
        for name in ('press_time', 'release_time', 'approach', 'depth', 'hold_time',
                     'rest_time'):
            check_number(VirtualDeviceError, name, getattr(self, name),
                         positive=name in ('press_time', 'release_time'))
        object.__setattr__(self, 'direction', tuple(c / norm for c in self.direction))

    @property
    def period(self) -> float:
        """s, one cycle."""
        return self.press_time + self.hold_time + self.release_time + self.rest_time

    def setpoint(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,) m, velocity (3,) m/s, quaternion (4,) x y z w) at t s from the start."""
        start, travel = -self.approach, self.approach + self.depth
        if t < 0 or (self.cycles and t >= self.cycles * self.period):
            s, ds = start, 0.0
        else:
            u = t % self.period
            if u < self.press_time:
                s, ds = _half_cosine(u / self.press_time, start, travel, self.press_time)
            elif u < self.press_time + self.hold_time:
                s, ds = start + travel, 0.0
            elif u < self.press_time + self.hold_time + self.release_time:
                s, ds = _half_cosine((u - self.press_time - self.hold_time) / self.release_time,
                                     start + travel, -travel, self.release_time)
            else:
                s, ds = start, 0.0
        d = np.array(self.direction)
        return np.array(self.target) + s * d, ds * d, IDENTITY


class TrajectoryPattern:
    """A TRAJ.csv trajectory played as stylus poses in the device frame.

    The file's x, y, z (m, or mm when read so) and orientation are taken as device-frame poses;
    time runs from the file's first row. After the last row the pose is held, or with ``loop`` the
    trajectory starts again (it should then end where it starts: the jump is not smoothed here).
    """

    def __init__(self, trajectory: Trajectory, loop: bool = False) -> None:
        self.trajectory = trajectory
        self.loop = loop and trajectory.end > trajectory.start
        times, positions = trajectory.times, trajectory.positions
        # (k - 1, 3) m/s: the velocity of the linear interpolation on each segment
        self._slopes = np.diff(positions, axis=0) / np.diff(times)[:, None]

    def setpoint(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,) m, velocity (3,) m/s, quaternion (4,) x y z w) at t s from the start."""
        traj = self.trajectory
        if self.loop:
            t = t % (traj.end - traj.start)
        t = traj.start + max(t, 0.0)
        pose = traj.pose(t)
        k = int(np.searchsorted(traj.times, t, side='right')) - 1
        velocity = self._slopes[k] if 0 <= k < len(self._slopes) else np.zeros(3)
        return pose.position, velocity, pose.orientation


def _half_cosine(u: float, start: float, travel: float, duration: float) -> tuple[float, float]:
    """Position and speed at fraction u in [0, 1) of a half-cosine move of ``travel``."""
    return (start + travel * (1 - math.cos(math.pi * u)) / 2,
            travel * math.pi * math.sin(math.pi * u) / (2 * duration))


def command_share(age: float, timeout: float, ramp_time: float) -> float:
    """The share of the last device command applied when it is ``age`` s old: 1 up to
    ``timeout`` s, then falling linearly to 0 over ``ramp_time`` s (0: at once); 0 for an infinite
    age (no command yet)."""
    late = age - timeout
    if late <= 0.0:
        return 1.0
    return max(0.0, 1.0 - late / ramp_time) if ramp_time > 0.0 else 0.0


class HandModel:
    """A hand holding the stylus: m x'' = k (x_set - x) + c (v_set - v) + F_device.

    mass : kg; stiffness : N/m; damping : N s/m (mass, stiffness > 0, damping >= 0).

    Integrated by semi-implicit Euler (velocity, then position): with e = x - x_set and a fixed
    set-point and force, one step of dt = h maps (e, v) by

        [e']   [1 - h^2 k/m   h (1 - h c/m)] [e]
        [v'] = [ -h k/m          1 - h c/m ] [v],   trace 2 - h^2 k/m - h c/m, det 1 - h c/m.

    Both eigenvalues lie inside the unit circle (Jury: |det| < 1 and |trace| < 1 + det) iff
    h c < 2 m and k h^2 + 2 c h < 4 m; the second implies the first. The step is therefore stable
    iff dt < :meth:`max_dt` = 4 m / (c + sqrt(c^2 + 4 m k)), which is 2 sqrt(m / k) undamped and
    less with damping (0.024 s at the defaults 0.1 kg, 200 N/m, 6 N s/m). At the limit an
    eigenvalue reaches -1: the stylus flips from side to side of the set-point every step. The
    limit is that of the hand alone; the device force (tissue felt through the bridge) stiffens
    the closed loop further.
    """

    def __init__(self, mass: float, stiffness: float, damping: float,
                 position: np.ndarray) -> None:
        self.mass = check_number(VirtualDeviceError, 'hand mass', mass)
        self.stiffness = check_number(VirtualDeviceError, 'hand stiffness', stiffness)
        self.damping = check_number(VirtualDeviceError, 'hand damping', damping, positive=False)
        self.position = np.array(position, dtype=float)    # (3,) m, device frame
        self.velocity = np.zeros(3)                         # (3,) m/s

    @property
    def max_dt(self) -> float:
        """s, the longest stable step: 4 m / (c + sqrt(c^2 + 4 m k)) (see the class docstring)."""
        m, k, c = self.mass, self.stiffness, self.damping
        return 4.0 * m / (c + math.sqrt(c * c + 4.0 * m * k))

    def step(self, setpoint: np.ndarray, setpoint_velocity: np.ndarray, force: np.ndarray,
             dt: float) -> np.ndarray:
        """Advance by dt (s) under the device force (3,) N; returns the new position (3,) m."""
        accel = (self.stiffness * (setpoint - self.position)
                 + self.damping * (setpoint_velocity - self.velocity) + force) / self.mass
        self.velocity = self.velocity + accel * dt
        self.position = self.position + self.velocity * dt
        return self.position

    def reset(self, position: np.ndarray) -> None:
        """Put the stylus at rest at ``position`` (3,) m."""
        self.position = np.array(position, dtype=float)
        self.velocity = np.zeros(3)


class VirtualDevice(Node):
    """Publishes stylus poses along a probing pattern, optionally through a hand model."""

    pattern: ProbingPattern | TrajectoryPattern
    hand: HandModel | None
    device_frame: str
    published: int                  # poses published
    answered: int                   # servo_cf replies that matched a published pose
    resets: int                     # hand model resets (diverged or strayed)
    applied_force: np.ndarray       # (3,) N, device frame: the force applied at the last tick
    command_time: float             # monotonic s of the last valid command's arrival
    released_at: float              # monotonic s of the first tick at zero force since that
    #                                 command timed out (NaN: not timed out)
    deadlines_missed: int           # requested QoS deadlines missed on servo_cf

    def __init__(self, **node_options) -> None:
        """node_options : passed to rclpy's Node (e.g. context, parameter_overrides)."""
        super().__init__('virtual_device', **node_options)
        self.device_frame = declare(self, 'device_frame', 'device',
                                    'frame id of the published poses')
        rate = declare(self, 'rate', 1000.0, 'pose publishing and hand integration rate',
                       low=1.0, high=5000.0, unit='Hz')
        d = ProbingPattern()                        # the defaults, one source
        self.pattern = ProbingPattern(
            target=tuple(declare_vector(self, 'target', d.target,
                                        'point pressed onto, device frame', unit='m')),
            direction=tuple(declare_vector(self, 'press_direction', d.direction,
                                           'press direction, device frame')),
            approach=declare(self, 'approach', d.approach, 'rest distance before the target',
                             low=0.0, high=1.0, unit='m'),
            depth=declare(self, 'depth', d.depth, 'press depth beyond the target',
                          low=0.0, high=0.5, unit='m'),
            press_time=declare(self, 'press_time', d.press_time, 'duration of the press',
                               low=1e-3, high=600.0, unit='s'),
            hold_time=declare(self, 'hold_time', d.hold_time, 'duration of the hold',
                              low=0.0, high=600.0, unit='s'),
            release_time=declare(self, 'release_time', d.release_time, 'duration of the release',
                                 low=1e-3, high=600.0, unit='s'),
            rest_time=declare(self, 'rest_time', d.rest_time, 'rest between cycles',
                              low=0.0, high=600.0, unit='s'),
            cycles=declare(self, 'cycles', d.cycles, 'cycles to run (0: forever)', low=0,
                           high=1_000_000))
        trajectory = declare(self, 'trajectory', '',
                             'TRAJ.csv file of device-frame poses (t,x,y,z[,qx,qy,qz,qw]) played '
                             'instead of the probing pattern; empty: the pattern')
        units = declare(self, 'trajectory_units', 'm', 'unit of x, y, z in the trajectory: '
                        + ' or '.join(sorted(UNITS)))
        loop = declare(self, 'loop', False, 'repeat the trajectory when it ends')
        if trajectory:
            self.pattern = TrajectoryPattern(read_trajectory(trajectory, units), loop)
        use_hand = declare(self, 'hand_model', True,
                           'close the loop through a mass-spring-damper hand')
        mass = declare(self, 'hand_mass', 0.1, 'hand and stylus mass', low=1e-3, high=10.0,
                       unit='kg')
        stiffness = declare(self, 'hand_stiffness', 200.0, 'hand grip stiffness',
                            low=1.0, high=1e5, unit='N/m')
        damping = declare(self, 'hand_damping', 6.0, 'hand grip damping', low=0.0, high=1e4,
                          unit='N s/m')
        self._max_deviation = declare(self, 'max_deviation', 0.05,
                                      'hand reset beyond this distance from the set-point',
                                      low=1e-4, high=1.0, unit='m')
        self._force_limit = declare(self, 'force_limit', 20.0,
                                    'device wrenches are clamped to this before the hand feels '
                                    'them', low=0.0, high=1000.0, unit='N')
        self._command_timeout = declare(
            self, 'command_timeout', 0.04, 'with no device command for this long the applied '
            'force ramps to zero; also the QoS deadline requested on servo_cf (at least the '
            "bridge's command_deadline, or the two are incompatible)", low=1e-3, high=1.0,
            unit='s')
        self._command_ramp_time = declare(
            self, 'command_ramp_time', 0.02, 'duration of that ramp from the last command to '
            'zero (0: a step)', low=0.0, high=1.0, unit='s')
        self._dt = 1.0 / rate
        start = self.pattern.setpoint(0.0)[0]
        self.hand = HandModel(mass, stiffness, damping, start) if use_hand else None
        if self.hand is not None and not self._dt < self.hand.max_dt:
            raise ParameterError(
                f'{self.get_name()}: parameters hand_mass {mass:g} kg, hand_stiffness '
                f'{stiffness:g} N/m and hand_damping {damping:g} N s/m make the hand model '
                f'unstable at rate {rate:g} Hz: its step of {self._dt * 1e3:.3g} ms must be under '
                f'4 m / (c + sqrt(c^2 + 4 m k)) = {self.hand.max_dt * 1e3:.3g} ms (raise '
                f'hand_mass or rate, or lower hand_stiffness or hand_damping)')
        self.published = self.answered = self.resets = self.deadlines_missed = 0
        self.applied_force = np.zeros(3)
        self.command_time = -math.inf
        self.released_at = math.nan
        self._wrench_intake = Intake(self, 'device wrench', 'ignored')
        self._command = np.zeros(3)                  # N, device frame, last valid device wrench
        self._sent: dict[int, None] = {}             # stamps (ns) of recent poses, oldest first
        self._latency = np.zeros(LATENCY_SAMPLES)    # s, ring buffer of round trips
        self._pose = StampedCodec(PoseStamped, self.device_frame)       # CDR bytes out and in
        self._wrench = StampedCodec(WrenchStamped, self.device_frame)
        self._pose_pub = self.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
        self.create_subscription(
            WrenchStamped, 'servo_cf', self._on_wrench,
            with_deadline(STREAM_QOS, self._command_timeout), raw=True,
            event_callbacks=SubscriptionEventCallbacks(deadline=self._on_deadline_missed))
        self.create_timer(self._dt, self._on_tick)
        source = (f'trajectory {trajectory}' if trajectory else
                  f'probing {self.pattern.target} along {self.pattern.direction}')
        self.get_logger().info(f'{source} in {self.device_frame!r} at {rate:.0f} Hz, hand model '
                               f'{"on" if use_hand else "off"}')

    def _on_tick(self) -> None:
        # the pattern runs on the device's own clock, one step of dt a tick: a tick the timer ran
        # late moves the set-point no further than any other, so the hand never feels it jump
        self._apply_force(time.monotonic())
        setpoint, velocity, orientation = self.pattern.setpoint(self.published * self._dt)
        position = setpoint
        if self.hand is not None:
            position = self.hand.step(setpoint, velocity, self.applied_force, self._dt)
            deviation = position - setpoint
            if not (np.isfinite(position).all()
                    and float(deviation @ deviation) <= self._max_deviation ** 2):
                self.resets += 1
                self.get_logger().warning(
                    f'hand model strayed {np.linalg.norm(deviation):.3g} m from the set-point: '
                    f'reset onto it', throttle_duration_sec=WARN_PERIOD_S)
                self.hand.reset(setpoint)
                position = setpoint
        stamp = time.time_ns()
        self._pose_pub.publish(self._pose.encode(stamp, (*position, *orientation)))
        self.published += 1
        self._sent[stamp] = None
        if len(self._sent) > 1000:                   # replies older than a second are lost
            del self._sent[next(iter(self._sent))]

    def _apply_force(self, now: float) -> None:
        """The force applied at monotonic ``now`` s: the last command, ramped to zero once it is
        older than command_timeout; notes the first tick at zero in :attr:`released_at`."""
        share = command_share(now - self.command_time, self._command_timeout,
                              self._command_ramp_time)
        self.applied_force = self._command * share
        if share == 0.0 and math.isnan(self.released_at) and math.isfinite(self.command_time):
            self.released_at = now
            self.get_logger().warning(
                f'no device command for {(now - self.command_time) * 1e3:.0f} ms: force at zero',
                throttle_duration_sec=WARN_PERIOD_S)

    def _on_deadline_missed(self, event: QoSRequestedDeadlineMissedInfo) -> None:
        self.deadlines_missed = event.total_count
        if math.isfinite(self.command_time):        # none expected before the first command
            self.get_logger().warning(
                f'servo_cf missed its QoS deadline of {self._command_timeout * 1e3:.0f} ms '
                f'({event.total_count} in all): the force ramps to zero',
                throttle_duration_sec=WARN_PERIOD_S)

    def _on_wrench(self, data: bytes) -> None:
        received = time.time_ns()
        decoded = self._wrench_intake.decode(self._wrench, data, check_frame=False)
        if decoded is None:
            return
        wrench, stamp, frame = decoded
        force = wrench[:3]
        if stamp in self._sent:
            del self._sent[stamp]
            self._latency[self.answered % LATENCY_SAMPLES] = (received - stamp) * 1e-9
            self.answered += 1
        if frame not in (self.device_frame, ''):
            self._wrench_intake.refuse(f'in frame {frame!r}, expected {self.device_frame!r}',
                                       'frame')
            return
        if not np.isfinite(force).all():
            self._wrench_intake.refuse('with NaN/Inf')
            return
        magnitude = float(np.sqrt(force @ force))
        if magnitude > self._force_limit:
            force = force * (self._force_limit / magnitude)
        self._command, self.command_time, self.released_at = force, time.monotonic(), math.nan

    def latency_summary(self) -> dict[str, float]:
        """published, answered, answered_fraction, p50_ms, p99_ms (of the pose -> wrench trip)."""
        samples = self._latency[:min(self.answered, LATENCY_SAMPLES)]
        p50, p99 = (np.percentile(samples, (50, 99)) * 1e3) if len(samples) else (math.nan,) * 2
        return {'published': self.published, 'answered': self.answered,
                'answered_fraction': self.answered / self.published if self.published else 0.0,
                'p50_ms': float(p50), 'p99_ms': float(p99)}

    def before_shutdown(self) -> None:
        """Called by :func:`msgs_util.nodes.run_node`: log the round-trip figures."""
        s = self.latency_summary()
        self.get_logger().info(
            f'{s["published"]} poses, {s["answered_fraction"]:.1%} answered, pose -> wrench '
            f'p50 {s["p50_ms"]:.3f} ms, p99 {s["p99_ms"]:.3f} ms, hand resets {self.resets}, '
            f'servo_cf deadlines missed {self.deadlines_missed}')


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``virtual_device`` (:func:`msgs_util.nodes.run_node`)."""
    return run_node(VirtualDevice, argv, description=__doc__.splitlines()[0],
                    params_file='virtual_device.yaml')


if __name__ == '__main__':
    raise SystemExit(main())
