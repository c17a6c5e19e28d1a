"""The ``haptic_bridge`` node: device pose -> tool pose in the scene, feedback -> device wrench.

Topics (relative names, remappable; QoS from :mod:`msgs_util.nodes`):

- in  ``measured_cp`` (geometry_msgs/PoseStamped, frame ``device_frame``, m; taken best effort,
  depth 1, so a reliable or a best-effort publisher matches): the stylus pose (CRTK name). Every
  message is answered by one ``servo_cf`` message.
- out ``tool_pose`` (geometry_msgs/PoseStamped, frame ``scene_frame``, stamped with the device
  pose's stamp, or with the bridge's ``time.time_ns()`` if the device pose's stamp is 0): the
  mapped tool pose, the simulator's displacement constraint. Not published
  for a refused pose. Offered reliable with a second of history (``RECORD_QOS``), so that a
  session recording holds every one (re-simulation needs the pose of each physics step); the
  simulator takes it best effort, depth 1, the newest pose only.
- in  ``feedback_wrench`` (geometry_msgs/WrenchStamped, scene frame, N and N m; best effort): the
  simulator's feedback force on the hand, stamped with the stamp of the tool pose it answers.
  Feedback stamped before the tool poses of the last ``feedback_timeout`` or after the latest one
  is refused (:mod:`.safety`, rule 1): replayed feedback, or a simulator answering poses of
  another bridge or none, never reaches the device (replay itself refuses a live graph).
- out ``servo_cf`` (geometry_msgs/WrenchStamped, frame ``device_frame``; offered reliable, depth
  1, ``COMMAND_QOS``: a driver subscribing reliable, the rclpy/rclcpp default, or best effort
  gets it; with a QoS deadline of ``command_deadline``, which a driver may request, as long or
  longer, to learn that commands stopped): the filtered device wrench (CRTK name), stamped with
  the stamp of the device pose it answers.
- out ``servo_cf_wrench`` (geometry_msgs/Wrench) if ``wrench_adapter``, for drivers that take an
  unstamped wrench (Touch X); out ``servo_cf_array`` (std_msgs/Float64MultiArray, [fx fy fz] or
  [fx fy fz tx ty tz]) if ``array_adapter`` is 3 or 6 (Force Dimension through ros2_control's
  forward_command_controller, which subscribes reliable); both with the QoS of ``servo_cf``.
- in  ``joy`` (sensor_msgs/Joy; taken best effort, depth 10: any publisher matches) if
  ``clutch_button`` >= 0: the clutch, held while that button is pressed.
- out ``workspace`` (visualization_msgs/Marker, scene frame; reliable, transient local): the
  workspace box, once.
- out ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) at ``diagnostics_rate`` if > 0.

Services: ``~/emergency_stop`` (std_srvs/Trigger: zero wrench at once, latched) and ``~/reset``
(std_srvs/Trigger: release it; the force comes back at the rate limit).

Bad input never crashes the node and never reaches the device: bad device poses and feedback
are refused, counted and warned (:mod:`.mapping`, :mod:`.safety`); a watchdog ramps the wrench to
zero when device poses stop; on shutdown a zero wrench is sent. The chain: docs/workstation.md,
"The safety chain".
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Wrench, WrenchStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Joy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from msgs_util.convert import StampedCodec, wrench, wrench_array
from msgs_util.nodes import (COMMAND_QOS, EVENT_QOS, LATCHED_QOS, RECORD_QOS, STREAM_QOS,
                             WARN_PERIOD_S, Intake, declare, declare_vector, run_node,
                             with_deadline)

from .mapping import MAPPING_DEFAULTS, DeviceMapping, StampOrder, check_device_pose
from .safety import SafetyFilter, SafetyLimits

#: How often the zero wrench is sent on shutdown, and how far apart (s): a best-effort driver may
#: drop one.
SHUTDOWN_REPEATS, SHUTDOWN_GAP_S = 3, 0.01
#: Buttons: best effort so that any publisher matches (joy_node publishes reliable), depth 10.
BUTTON_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)


#: The bridge parameters of the mapping (defaults: :data:`.mapping.MAPPING_DEFAULTS`) and of the
#: safety filter (defaults: :class:`.safety.SafetyLimits`): name -> (description, low, high,
#: unit); vectors (low None) are three finite numbers.
MAPPING_SPECS: dict[str, tuple[str, float | None, float | None, str]] = {
    'rotation_rpy': ('device -> scene rotation, fixed-axis roll pitch yaw', None, None, 'rad'),
    'scale': ('scene metres per device metre', 1e-3, 1e3, ''),
    'offset': ('scene position of the device origin', None, None, 'm'),
    'workspace_min': ('workspace box, lower corner, scene frame', None, None, 'm'),
    'workspace_max': ('workspace box, upper corner, scene frame', None, None, 'm'),
    'force_scale': ('device force per scene force (not tied to scale)', 1e-3, 1e3, ''),
    'max_step': ('largest tool move per device sample (pose jump limit), scene frame',
                 1e-6, 10.0, 'm')}
SAFETY_SPECS: dict[str, tuple[str, float, float, str]] = {
    'peak_force': ('device peak force limit', 0.01, 100.0, 'N'),
    'continuous_force': ('device continuous force limit (0: none)', 0.0, 100.0, 'N'),
    'continuous_window': ('time constant of the RMS force held to continuous_force',
                          0.1, 3600.0, 's'),
    'max_force_rate': ('force rate limit', 0.1, 1e5, 'N/s'),
    'peak_torque': ('device torque limit (0: no torque, 3-DoF devices)', 0.0, 10.0, 'N m'),
    'max_torque_rate': ('torque rate limit', 1e-3, 1e4, 'N m/s'),
    'feedback_timeout': ('simulator feedback older than this is stale', 1e-3, 1.0, 's'),
    'pose_timeout': ('device poses older than this are stale', 1e-3, 1.0, 's'),
    'stale_ramp_time': ('time to ramp from peak force to zero when stale', 1e-3, 1.0, 's'),
    'max_output_interval': ('longest device time (between the stamps of the poses answered) one '
                            'command step is granted, and how far the device time granted may '
                            'run ahead of the bridge clock: a step is at most max_force_rate '
                            'times it', 1e-4, 0.01, 's'),
    'force_travel': ('oscillation limit: force travel (sum of |steps|) allowed at the rate limit',
                     0.1, 1000.0, 'N'),
    'force_travel_rate': ('oscillation limit: average force travel rate once force_travel is '
                          'used (a swing at f Hz is at most this / (2 f) peak to peak)',
                          0.1, 1e5, 'N/s')}
SAFETY_DEFAULTS = SafetyLimits()


def _declare_spec(node: Node, name: str, default: Any, description: str, low: float | None,
                  high: float | None, unit: str) -> Any:
    """One parameter of :data:`MAPPING_SPECS` or :data:`SAFETY_SPECS`, declared on ``node``."""
    if low is None:
        return declare_vector(node, name, default, description, unit=unit)
    return declare(node, name, default, description, low=low, high=high, unit=unit)


class HapticBridge(Node):
    """Device pose -> tool pose, feedback -> safe device wrench (module docstring)."""

    mapping: DeviceMapping
    safety: SafetyFilter
    device_frame: str
    scene_frame: str
    clutch_button: int
    clutch: bool
    poses: int                      # device poses received
    clamped_poses: int              # tool poses clamped into the workspace
    jumps: int                      # tool poses slowed by the jump limit

    def __init__(self, **node_options) -> None:
        """node_options : passed to rclpy's Node (e.g. context, parameter_overrides)."""
        super().__init__('haptic_bridge', **node_options)
        self.device_frame = declare(self, 'device_frame', 'device',
                                    'frame id of the device poses and wrenches')
        self.scene_frame = declare(self, 'scene_frame', 'scene',
                                   'frame id of the scene (tool pose, feedback)')
        self.mapping = DeviceMapping.from_parameters(
            {name: _declare_spec(self, name, MAPPING_DEFAULTS[name], *spec)
             for name, spec in MAPPING_SPECS.items()})
        self.safety = SafetyFilter(SafetyLimits(**{
            name: _declare_spec(self, name, getattr(SAFETY_DEFAULTS, name), *spec)
            for name, spec in SAFETY_SPECS.items()}))
        self.clutch_button = declare(self, 'clutch_button', -1,
                                     'Joy button index of the clutch (-1: no clutch)',
                                     low=-1, high=127)
        wrench_adapter = declare(self, 'wrench_adapter', False,
                                 'also publish geometry_msgs/Wrench on servo_cf_wrench')
        self._array_components = declare(
            self, 'array_adapter', 0,
            'also publish std_msgs/Float64MultiArray on servo_cf_array: 0 no, 3 force, '
            '6 force and torque', low=0, high=6, step=3)
        command_qos = with_deadline(COMMAND_QOS, declare(
            self, 'command_deadline', 0.02,
            'QoS deadline offered on servo_cf and its adapters, for a driver to watch; a driver '
            'requesting a shorter one is incompatible and gets no command', low=1e-3, high=1.0,
            unit='s'))
        watchdog_rate = declare(self, 'watchdog_rate', 200.0,
                                'rate of the ramp to zero sent when device poses stop; the '
                                'device holds each command until the next, so the zero reaches '
                                'it at most pose_timeout + stale_ramp_time + 1 / watchdog_rate '
                                'after the last pose (at least 100 Hz: 10 ms late at most)',
                                low=100.0, high=2000.0, unit='Hz')
        diagnostics_rate = declare(self, 'diagnostics_rate', 1.0,
                                   'rate of /diagnostics (0: none)', low=0.0, high=100.0,
                                   unit='Hz')

        self.clutch = False
        self.poses = self.clamped_poses = self.jumps = 0
        self._pose_intake = Intake(self, 'device pose')
        self._feedback_intake = Intake(self, 'feedback wrench')
        self._stamp_order = StampOrder(round(self.safety.limits.pose_timeout * 1e9))
        self._ramping = False                    # watchdog is sending the ramp to zero

        self._tool_pub = self.create_publisher(PoseStamped, 'tool_pose', RECORD_QOS)
        self._servo_pub = self.create_publisher(WrenchStamped, 'servo_cf', command_qos)
        self._wrench_pub = (self.create_publisher(Wrench, 'servo_cf_wrench', command_qos)
                            if wrench_adapter else None)
        self._array_pub = (self.create_publisher(Float64MultiArray, 'servo_cf_array', command_qos)
                           if self._array_components else None)
        # CDR bytes in and out of the haptic-rate topics (msgs_util.convert.StampedCodec)
        self._device_pose = StampedCodec(PoseStamped, self.device_frame)
        self._feedback = StampedCodec(WrenchStamped, self.scene_frame)
        self._tool_pose = StampedCodec(PoseStamped, self.scene_frame)
        self._servo = StampedCodec(WrenchStamped, self.device_frame)
        self.create_subscription(PoseStamped, 'measured_cp', self._on_pose, STREAM_QOS, raw=True)
        self.create_subscription(WrenchStamped, 'feedback_wrench', self._on_feedback, STREAM_QOS,
                                 raw=True)
        if self.clutch_button >= 0:
            self.create_subscription(Joy, 'joy', self._on_joy, BUTTON_QOS)
        self.create_service(Trigger, '~/emergency_stop', self._on_emergency_stop)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_timer(1.0 / watchdog_rate, self._on_watchdog)
        if diagnostics_rate > 0:
            self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                          EVENT_QOS)
            self.create_timer(1.0 / diagnostics_rate, self._on_diagnostics)
        self._publish_workspace()
        self.get_logger().info(
            f'{self.device_frame} -> {self.scene_frame}: scale {self.mapping.scale}, force '
            f'limit {self.safety.limits.peak_force} N peak, '
            f'{self.safety.limits.continuous_force} N continuous')

    @property
    def refused_poses(self) -> int:
        """Device poses refused (message, NaN, frame, time, quaternion)."""
        return self._pose_intake.refused

    @property
    def refused_feedback(self) -> int:
        """Feedback wrenches refused (message, frame, NaN, stamp)."""
        return self._feedback_intake.refused

    # --- device poses ----------------------------------------------------------------------------

    def _on_pose(self, data: bytes) -> None:
        now = time.monotonic()
        self.poses += 1
        decoded = self._pose_intake.decode(self._device_pose, data, check_frame=False)
        if decoded is None:             # nothing to answer: its stamp is unknown
            return
        pose, stamp, frame = decoded
        position = pose[:3]
        quaternion = self._accept_pose(position, pose[3:], stamp, frame, now)
        if quaternion is not None:
            tool_stamp = stamp or time.time_ns()
            self.safety.note_pose(now, tool_stamp)
            tool = self.mapping.update(position, quaternion, self.clutch)
            if tool.clamped:
                self.clamped_poses += 1
                self.get_logger().warning('device pose outside the workspace: tool clamped to '
                                          'the workspace box', throttle_duration_sec=WARN_PERIOD_S)
            if tool.jumped:
                self.jumps += 1
                self.get_logger().warning(f'device pose jumped more than '
                                          f'{self.mapping.max_step} m: tool slowed down',
                                          throttle_duration_sec=WARN_PERIOD_S)
            self._tool_pub.publish(self._tool_pose.encode(tool_stamp,
                                                          (*tool.position, *tool.quaternion)))
        self._ramping = False
        force, torque = self.safety.output(now, engaged=not self.clutch)
        self._publish_wrench(force, torque, stamp)

    def _accept_pose(self, position: np.ndarray, quaternion: np.ndarray, stamp: int,
                     frame: str, now: float) -> np.ndarray | None:
        """Checks of one device pose: its unit quaternion, or None if refused (counted, warned);
        the caller notes an accepted pose to the safety filter."""
        intake = self._pose_intake
        unit, problem = check_device_pose(position, quaternion, frame, self.device_frame)
        if unit is None:
            intake.refuse(problem, 'values')
        elif not self._stamp_order.accept(stamp, round(now * 1e9)):
            intake.refuse(f'stamp went back {(self._stamp_order.last_stamp - stamp) / 1e6:.3f} '
                          f'ms', 'stamp')
        else:
            if not frame:
                intake.empty_frame(self.device_frame)
            return unit
        return None

    # --- feedback, clutch, services --------------------------------------------------------------

    def _on_feedback(self, data: bytes) -> None:
        decoded = self._feedback_intake.decode(self._feedback, data)
        if decoded is None:
            return
        wrench, stamp, _ = decoded
        force, torque = self.mapping.force_to_device(wrench[:3], wrench[3:])
        problem = self.safety.set_feedback(force, torque, time.monotonic(), stamp)
        if problem is not None:
            self._feedback_intake.refuse(problem, 'safety')

    def _on_joy(self, msg: Joy) -> None:
        if self.clutch_button < len(msg.buttons):
            self.clutch = bool(msg.buttons[self.clutch_button])
        else:
            self.get_logger().warning(f'Joy message has {len(msg.buttons)} buttons, the clutch '
                                      f'is button {self.clutch_button}',
                                      throttle_duration_sec=WARN_PERIOD_S)

    def _on_emergency_stop(self, request: Trigger.Request,
                           response: Trigger.Response) -> Trigger.Response:
        self.safety.emergency_stop()
        self.publish_zero()
        self.get_logger().error('emergency stop: device wrench held at zero until ~/reset')
        response.success, response.message = True, 'emergency stop: wrench zero until reset'
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        was_stopped = self.safety.stopped
        self.safety.reset()
        self.get_logger().info('reset: device wrench released')
        response.success = True
        response.message = 'emergency stop released' if was_stopped else 'was not stopped'
        return response

    # --- output ----------------------------------------------------------------------------------

    def _publish_wrench(self, force: np.ndarray, torque: np.ndarray, stamp: int) -> None:
        """servo_cf (and the adapters): force (3,) N, torque (3,) N m, device frame; stamp ns."""
        self._servo_pub.publish(self._servo.encode(stamp, (*force, *torque)))
        if self._wrench_pub is not None:
            self._wrench_pub.publish(wrench(force, torque))
        if self._array_pub is not None:
            self._array_pub.publish(
                wrench_array(force, torque if self._array_components == 6 else None))

    def _on_watchdog(self) -> None:
        """Device poses stopped: keep sending the filter's ramp to zero until it is zero."""
        now = time.monotonic()
        if self.safety.pose_age(now) <= self.safety.limits.pose_timeout:
            return
        if not self._ramping and not (self.safety.force.any() or self.safety.torque.any()):
            return
        if not self._ramping:
            self.get_logger().warning('device poses stopped: ramping the wrench to zero',
                                      throttle_duration_sec=WARN_PERIOD_S)
        force, torque = self.safety.output(now)
        self._ramping = bool(force.any() or torque.any())
        self._publish_wrench(force, torque, time.time_ns())

    def publish_zero(self) -> None:
        """Publish a zero wrench on every output now."""
        self._publish_wrench(np.zeros(3), np.zeros(3), time.time_ns())

    def before_shutdown(self) -> None:
        """Called by :func:`msgs_util.nodes.run_node` while the context is still valid."""
        self.safety.emergency_stop()
        for _ in range(SHUTDOWN_REPEATS):
            self.publish_zero()
            time.sleep(SHUTDOWN_GAP_S)

    def _publish_workspace(self) -> None:
        low, high = self.mapping.workspace_min, self.mapping.workspace_max
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            return
        marker = Marker(ns='workspace', id=0, type=Marker.CUBE, action=Marker.ADD)
        marker.header.frame_id = self.scene_frame
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = \
            ((low + high) / 2).tolist()
        marker.pose.orientation.w = 1.0
        marker.scale.x, marker.scale.y, marker.scale.z = np.maximum(high - low, 1e-6).tolist()
        marker.color.r = marker.color.g = marker.color.b = 0.8
        marker.color.a = 0.15
        self._workspace_pub = self.create_publisher(Marker, 'workspace', LATCHED_QOS)
        self._workspace_pub.publish(marker)

    def _on_diagnostics(self) -> None:
        now = time.monotonic()
        safety = self.safety
        status = DiagnosticStatus(name=f'{self.get_name()}: device safety',
                                  hardware_id=self.device_frame)
        if safety.stopped:
            status.level, status.message = DiagnosticStatus.ERROR, 'emergency stop'
        elif safety.stale(now):
            status.level, status.message = DiagnosticStatus.WARN, 'feedback or device poses stale'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'rendering'
        values = {
            'device_poses': self.poses, 'refused_poses': self.refused_poses,
            'clamped_poses': self.clamped_poses, 'pose_jumps': self.jumps,
            'refused_feedback': self.refused_feedback,
            'feedback_age_s': _age(safety.feedback_age(now)),
            'pose_age_s': _age(safety.pose_age(now)),
            'force_N': f'{math.sqrt(float(safety.force @ safety.force)):.4f}',
            'rms_force_N': f'{math.sqrt(safety.mean_square_force):.4f}',
            'force_travel_N': f'{safety.travel:.4f}',       # at force_travel: steps are cut
            'clutch': self.clutch, 'emergency_stop': safety.stopped,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)


def _age(seconds: float) -> str:
    return 'never' if math.isinf(seconds) else f'{seconds:.4f}'


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``haptic_bridge`` (:func:`msgs_util.nodes.run_node`)."""
    return run_node(HapticBridge, argv, description=__doc__.splitlines()[0],
                    params_file='bridge.yaml')


if __name__ == '__main__':
    raise SystemExit(main())
