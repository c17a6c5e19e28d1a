"""The demo's monitor node: waits for the loop device -> bridge -> simulator to close, watches
device poses, device wrenches, feedback and the simulator's diagnostics, and gives the figures
(rates, latencies in ms, forces in N, contact times in s, CPU use in %).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from msgs_util.convert import pose_stamped_arrays, wrench_stamped_arrays
from msgs_util.nodes import EVENT_QOS

from .domain import ros_context
from .supervisor import DEVICE, RECORDER, DemoFailed, Workstation, log, process_cpu_seconds

#: s to wait for the simulator's diagnostics after the run
DIAGNOSTICS_TIMEOUT_S = 5.0
#: The monitor's queue per stream (messages) and how often it is emptied (s).
MONITOR_QUEUE, MONITOR_POLL_S = 1000, 0.02
#: Set by SIGINT or SIGTERM during a run; the monitor then ends it as Ctrl-C does.
INTERRUPTED = threading.Event()


def interrupt(signum, frame) -> None:
    """SIGINT, SIGTERM: end the run at the monitor's next check (within 50 ms; why not at once:
    ``docs/demo.md``)."""
    INTERRUPTED.set()



def watch(workstation: Workstation, domain_id: int, duration: float,
             startup_timeout: float) -> dict:
    """Wait for the loop to close, watch it for ``duration`` s, return the measured figures."""
    context = ros_context(domain_id)
    executor = EventsExecutor(context=context)
    monitor = Monitor(context)
    executor.add_node(monitor)

    def spin_while(condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while condition():
            if INTERRUPTED.is_set():
                raise KeyboardInterrupt
            workstation.check()
            if time.monotonic() >= deadline:
                return False
            executor.spin_once(timeout_sec=0.05)
        return True

    try:
        if RECORDER in workstation.children:
            # the device starts once the recorder takes the simulator's steps and the tool poses
            # (as the simulator does): the session then holds every step and its pose
            if not spin_while(lambda: not (monitor.count_subscribers('physics_step') >= 1 and
                                           monitor.count_subscribers('tool_pose') >= 2),
                              startup_timeout):
                raise DemoFailed(f'the recorder did not subscribe within {startup_timeout:g} s\n'
                                 f'{workstation.tails(workstation.children)}')
        workstation.start([DEVICE])
        log(f'{DEVICE} (pid {workstation.children[DEVICE].pid}) started')
        if not spin_while(lambda: not (monitor.loop_closed and monitor.diagnostics),
                          startup_timeout):
            raise DemoFailed(f'the loop did not close within {startup_timeout:g} s (device poses '
                             f'seen: {monitor.seen_poses}, loop closed: {monitor.loop_closed})\n'
                             f'{workstation.tails(workstation.children)}')
        cpu0, own0, wall0 = workstation.cpu_seconds(), process_cpu_seconds('self'), time.monotonic()
        monitor.start_window()
        log(f'probing for {duration:g} s ...')
        spin_while(lambda: True, duration)
        monitor.end_window()
        cpu1, own1, wall1 = workstation.cpu_seconds(), process_cpu_seconds('self'), time.monotonic()
        spin_while(lambda: monitor.diagnostics_end is None, DIAGNOSTICS_TIMEOUT_S)
    finally:
        executor.remove_node(monitor)
        monitor.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
    wall = wall1 - wall0
    cpu = {name: 100.0 * (cpu1.get(name, 0.0) - cpu0[name]) / wall for name in cpu0}
    cpu['demo'] = 100.0 * (own1 - own0) / wall
    return monitor.summary(wall) | {'cpu_percent': {k: round(v, 1) for k, v in cpu.items()}}


#: Bulk CDR decoding of each stream's type.
_ARRAYS = {PoseStamped: pose_stamped_arrays, WrenchStamped: wrench_stamped_arrays}


class Monitor(Node):
    """Watches device poses, device wrenches, feedback and the simulator's diagnostics.

    The three streams are raw subscriptions of a second node that no executor spins, emptied by
    a timer and decoded with numpy, each message with its receive time (why: ``docs/demo.md``).
    """

    def __init__(self, context) -> None:
        super().__init__('demo_monitor', context=context)
        self.window: list[float] = [math.inf, math.inf]    # ns, [start, end) of the recording
        self.loop_closed = False             # a feedback wrench answered a device pose
        self.seen_poses = 0
        self._recent: dict[int, None] = {}   # stamps of the latest device poses
        self.poses: set[int] = set()         # device poses sent during the recording
        self.device_latency: dict[int, float] = {}     # stamp -> s, first servo_cf
        self.feedback_latency: dict[int, float] = {}   # stamp -> s, first feedback
        self.device_force: list[float] = []  # N, |F| of every servo_cf received in it
        self.feedback_force: list[float] = []
        self.diagnostics: dict[str, str] | None = None      # latest simulator values
        self.diagnostics_start: dict[str, str] | None = None
        self.diagnostics_end: dict[str, str] | None = None
        self._io = Node('demo_monitor_streams', context=context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=MONITOR_QUEUE,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
        self._streams = [(self._io.create_subscription(msg_type, topic, lambda _: None, qos,
                                                       raw=True), msg_type, handler)
                         for topic, msg_type, handler in (
                             ('measured_cp', PoseStamped, self._on_pose),
                             ('servo_cf', WrenchStamped, self._on_device_wrench),
                             ('feedback_wrench', WrenchStamped, self._on_feedback))]
        self.create_timer(MONITOR_POLL_S, self._poll)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 EVENT_QOS)

    def start_window(self) -> None:
        self._poll()
        self.window[0] = time.time_ns()

    def end_window(self) -> None:
        self.window[1] = time.time_ns()
        self._poll()

    def _in_window(self, t: int) -> bool:
        return self.window[0] <= t < self.window[1]

    def _poll(self) -> None:
        for subscription, msg_type, handler in self._streams:
            handle = subscription.handle
            taken = []
            with handle:
                while (message := handle.take_message(msg_type, True)) is not None:
                    taken.append(message)
            if not taken:
                continue
            decoded = _ARRAYS[msg_type]([data for data, _ in taken])
            forces = np.linalg.norm(decoded.values[:, :3], axis=1)   # of wrenches
            for (_, info), stamp, force, valid in zip(taken, decoded.stamps.tolist(),
                                                      forces.tolist(), decoded.valid):
                if valid:
                    handler(stamp, force, info['received_timestamp'] or time.time_ns())

    def _on_pose(self, stamp: int, _force: float, _received: int) -> None:
        self.seen_poses += 1
        self._recent[stamp] = None
        if len(self._recent) > 2000:
            del self._recent[next(iter(self._recent))]
        if self._in_window(stamp):           # the stamp is the device's send time
            self.poses.add(stamp)

    def _on_device_wrench(self, stamp: int, force: float, received: int) -> None:
        if self._in_window(received):
            self.device_force.append(force)
        if stamp in self.poses and stamp not in self.device_latency:
            self.device_latency[stamp] = (received - stamp) * 1e-9

    def _on_feedback(self, stamp: int, force: float, received: int) -> None:
        self.loop_closed = self.loop_closed or stamp in self._recent
        if self._in_window(received):
            self.feedback_force.append(force)
        if stamp in self.poses and stamp not in self.feedback_latency:
            self.feedback_latency[stamp] = (received - stamp) * 1e-9

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith('simulator'):
                self.diagnostics = {v.key: v.value for v in status.values}
                now = time.time_ns()
                if now >= self.window[0] and self.diagnostics_start is None:
                    self.diagnostics_start = self.diagnostics
                elif now >= self.window[1] and self.diagnostics_end is None:
                    self.diagnostics_end = self.diagnostics

    def destroy_node(self) -> None:
        self._io.destroy_node()
        super().destroy_node()

    def summary(self, wall: float) -> dict:
        """The figures of the recording (``wall`` s long; ``docs/demo.md``)."""
        start = self.diagnostics_start or {}
        end = self.diagnostics_end or self.diagnostics or {}

        def delta(key: str) -> float:
            return float(end.get(key, 'nan')) - float(start.get(key, 'nan'))
        running = delta('running_time_s')
        organs = sorted(k.split('/', 1)[1] for k in end if k.startswith('contact_time_s/'))
        device = np.array(list(self.device_latency.values())) * 1e3
        feedback = np.array(list(self.feedback_latency.values())) * 1e3
        return {
            'duration_s': round(wall, 3),
            'physics_hz': _round(delta('steps') / running),
            'physics_target_hz': _round(float(end.get('target_rate_hz', 'nan'))),
            'real_time_factor': _round(delta('simulated_time_s') / running, 3),
            'device_poses': len(self.poses),
            'answered_fraction': _round(len(self.device_latency) / max(len(self.poses), 1),
                                        4),
            'p50_ms': _percentile(device, 50), 'p99_ms': _percentile(device, 99),
            'feedback_answered_fraction': _round(
                len(self.feedback_latency) / max(len(self.poses), 1), 4),
            'feedback_p50_ms': _percentile(feedback, 50),
            'feedback_p99_ms': _percentile(feedback, 99),
            **_force_figures('force', self.feedback_force),
            **_force_figures('device_force', self.device_force),
            'contact_time_s': {o: _round(delta(f'contact_time_s/{o}'), 3) for o in organs},
        }


def _round(value: float, digits: int = 1) -> float | None:
    return round(value, digits) if math.isfinite(value) else None


def _percentile(samples: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(samples, q)), 3) if len(samples) else None


def _force_figures(prefix: str, magnitudes: list[float]) -> dict:
    """Peak and mean (over the samples in contact, |F| > 0) of force magnitudes, N."""
    values = np.array(magnitudes)
    touching = values[values > 0]
    return {f'{prefix}_peak_N': round(float(values.max()), 4) if len(values) else 0.0,
            f'{prefix}_mean_N': round(float(touching.mean()), 4) if len(touching) else 0.0}
