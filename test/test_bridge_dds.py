"""haptic_bridge over real DDS: in one process (bridge and probe in one executor) and across
processes (the bridge, or a stand-in simulator, as a child process that is stopped by a signal)."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rclpy
import rclpy.exceptions
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, Wrench, WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Joy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from support import pose_stamped, spin_until, swings, wrench_stamped, wrench_stamped_from_msg

from haptic_bridge.bridge_node import HapticBridge
from haptic_bridge.mapping import DeviceMapping
from haptic_bridge.safety import SafetyLimits
from msgs_util.convert import pose_from_msg
from msgs_util.nodes import STREAM_QOS, ParameterError
from soft_tissue_sim.geometry.transforms import quaternion_from_rpy

REPO = Path(__file__).resolve().parents[1]
IDENTITY = (0.0, 0.0, 0.0, 1.0)
YAW_90 = [0.0, 0.0, math.pi / 2]     # device x -> scene y, device y -> scene -x
#: Generous bounds for a loaded 2-core machine (s).
CONNECT_TIMEOUT, REPLY_TIMEOUT, SLACK = 20.0, 1.0, 0.15

#: Fast response for tests that are not about the rate limit or the continuous limit.
FAST = {'continuous_force': 0.0, 'max_force_rate': 1e5, 'diagnostics_rate': 0.0}


@dataclass
class Reply:
    received: float          # monotonic s
    force: np.ndarray        # N, device frame
    torque: np.ndarray
    stamp: int               # ns, of the pose answered
    frame: str


class Probe(Node):
    """Stands in for the device driver (poses out, wrenches in) and the simulator (feedback out)."""

    def __init__(self, context: Context) -> None:
        super().__init__('probe', context=context)
        self.pose_pub = self.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
        self.feedback_pub = self.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)
        self.joy_pub = self.create_publisher(Joy, 'joy', 10)
        self.replies: list[Reply] = []
        self.by_stamp: dict[int, Reply] = {}
        self.sent_at: dict[int, float] = {}          # pose stamp -> monotonic s it was sent
        self.tool: dict[int, tuple[np.ndarray, np.ndarray, str]] = {}
        self.tool_stamp = 0                          # ns, stamp of the latest tool pose
        self.feedback_seen: list[float] = []
        self.adapters: dict[str, list] = {'wrench': [], 'array': []}
        self.create_subscription(WrenchStamped, 'servo_cf', self._on_reply, STREAM_QOS)
        self.create_subscription(PoseStamped, 'tool_pose', self._on_tool, STREAM_QOS)
        self.create_subscription(WrenchStamped, 'feedback_wrench',
                                 lambda m: self.feedback_seen.append(time.monotonic()), STREAM_QOS)
        self.create_subscription(Wrench, 'servo_cf_wrench',
                                 lambda m: self.adapters['wrench'].append(m), STREAM_QOS)
        self.create_subscription(Float64MultiArray, 'servo_cf_array',
                                 lambda m: self.adapters['array'].append(m), STREAM_QOS)
        self._stamp = 1_000_000_000

    def _on_reply(self, msg: WrenchStamped) -> None:
        force, torque, stamp, frame = wrench_stamped_from_msg(msg)
        reply = Reply(time.monotonic(), force, torque, stamp, frame)
        self.replies.append(reply)
        self.by_stamp[stamp] = reply

    def _on_tool(self, msg: PoseStamped) -> None:
        p, q, stamp, frame = pose_from_msg(msg)
        self.tool[stamp] = (p, q, frame)
        self.tool_stamp = stamp

    def next_stamp(self) -> int:
        """A device pose stamp after every one sent so far (ns)."""
        self._stamp += 1_000_000
        return self._stamp

    def jump_clock(self, seconds: float) -> None:
        """The device's clock jumps: the next stamp is ``seconds`` later than due."""
        self._stamp += round(seconds * 1e9)

    def send_pose(self, position, quaternion=IDENTITY, frame='device', stamp=None) -> int:
        stamp = self.next_stamp() if stamp is None else stamp
        self.sent_at[stamp] = time.monotonic()
        self.pose_pub.publish(pose_stamped(np.asarray(position, float),
                                           np.asarray(quaternion, float), stamp, frame))
        return stamp

    def send_feedback(self, force, torque=(0.0, 0.0, 0.0), frame='scene', stamp=None) -> None:
        """Feedback stamped ``stamp`` (ns); by default that of the latest tool pose, which a
        simulator answers."""
        self.feedback_pub.publish(wrench_stamped(np.asarray(force, float),
                                                 np.asarray(torque, float),
                                                 self.tool_stamp if stamp is None else stamp,
                                                 frame))


def exchange(executor, probe: Probe, position, feedback=None, **pose) -> Reply | None:
    """Send feedback (if given) and one device pose; spin until the pose's reply arrives."""
    if feedback is not None:
        probe.send_feedback(feedback)
    stamp = probe.send_pose(position, **pose)
    spin_until(executor, lambda: stamp in probe.by_stamp, REPLY_TIMEOUT)
    return probe.by_stamp.get(stamp)


def run_for(executor, probe, seconds, position=(0.0, 0.0, 0.0), feedback=None) -> list[Reply]:
    """Lock-step exchanges for ``seconds``; returns the replies received meanwhile."""
    start = len(probe.replies)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        exchange(executor, probe, position, feedback)
    return probe.replies[start:]


def settle(executor, probe, feedback, seconds: float = 2.0) -> Reply:
    """Lock-step exchanges with ``feedback`` until the device wrench is that force (at most
    ``seconds``: on a loaded machine an exchange can outlast feedback_timeout); the last reply."""
    end = time.monotonic() + seconds
    while True:
        reply = exchange(executor, probe, (0.0, 0.0, 0.0), feedback)
        if (reply is not None and np.allclose(reply.force, feedback)) or time.monotonic() > end:
            return reply


def connect(executor, probe: Probe, subscribers: int = 1) -> None:
    """Wait until the bridge answers poses and hears feedback, and the probe hears its tool
    poses (feedback is stamped with the latest: before, it was refused)."""
    def ready():
        if probe.feedback_pub.get_subscription_count() < subscribers + 1:   # + the probe
            return False
        reply = exchange(executor, probe, (0.0, 0.0, 0.0))
        return reply is not None and spin_until(executor, lambda: reply.stamp in probe.tool,
                                                0.05)
    deadline = time.monotonic() + CONNECT_TIMEOUT
    while not ready():
        assert time.monotonic() < deadline, 'the bridge did not connect'
        spin_until(executor, lambda: False, 0.05)


@pytest.fixture
def graph():
    """start(**parameters) -> (executor, bridge, probe) in a private rclpy context."""
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    nodes = []

    def start(**parameters):
        bridge = HapticBridge(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in parameters.items()])
        probe = Probe(context)
        for node in (bridge, probe):
            executor.add_node(node)
            nodes.append(node)
        connect(executor, probe)
        return executor, bridge, probe

    yield start
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)


@pytest.fixture
def processes():
    """Child processes started by a test; stopped with SIGINT (then SIGKILL) at teardown."""
    children: list[subprocess.Popen] = []
    yield children
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGINT)
    for child in children:
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def _norm(v) -> float:
    return float(np.linalg.norm(v))


# --- in one process ------------------------------------------------------------------------------

def test_pose_in_gives_tool_pose_in_scene_and_rotated_wrench_in_device_frame(graph):
    params = dict(FAST, scale=2.0, rotation_rpy=YAW_90, offset=[0.1, 0.0, 0.0],
                  wrench_adapter=True, array_adapter=6)
    executor, bridge, probe = graph(**params)
    device_p = np.array([0.01, 0.02, 0.03])
    device_q = quaternion_from_rpy(0.1, 0.0, 0.0)
    replies = [exchange(executor, probe, device_p, feedback=(0.0, 1.5, 0.0), quaternion=device_q)
               for _ in range(30)]
    last = replies[-1]
    # the scene force +y (anterior: pushes the hand up in the scene) is device +x under yaw 90
    assert last.frame == 'device'
    np.testing.assert_allclose(last.force, [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(last.torque, [0.0, 0.0, 0.0])
    # the tool pose: scale * R p + offset, in the scene frame, stamped like the device pose
    tool_p, tool_q, frame = probe.tool[last.stamp]
    assert frame == 'scene'
    np.testing.assert_allclose(tool_p, [0.1 - 0.04, 0.02, 0.06], atol=1e-12)
    # and it maps back onto the device pose (the frame mapping round-trips over DDS)
    mapping = DeviceMapping(scale=2.0, rotation=quaternion_from_rpy(*YAW_90),
                            offset=(0.1, 0.0, 0.0))
    back_p, back_q = mapping.unmap_pose(tool_p, tool_q)
    np.testing.assert_allclose(back_p, device_p, atol=1e-12)
    np.testing.assert_allclose(abs(back_q @ device_q), 1.0, atol=1e-12)
    # every pose was answered; the adapters carry the same wrench
    assert all(r is not None for r in replies)
    spin_until(executor, lambda: probe.adapters['wrench'] and probe.adapters['array'], 1.0)
    assert probe.adapters['wrench'][-1].force.x == pytest.approx(1.5)
    np.testing.assert_allclose(probe.adapters['array'][-1].data, [1.5, 0, 0, 0, 0, 0], atol=1e-12)


def test_a_driver_with_default_qos_gets_the_wrenches_and_is_heard(graph):
    # A driver written the usual way, create_publisher/create_subscription(type, topic, 10): its
    # subscriptions are reliable, as is ros2_control's forward_command_controller's. The bridge's
    # device outputs were best effort, which matches no reliable reader: no force at all reached
    # such a driver. Its reliable measured_cp, and a best-effort joy, are heard.
    executor, bridge, probe = graph(**FAST, wrench_adapter=True, array_adapter=3, clutch_button=0)
    driver = Node('driver', context=probe.context)
    executor.add_node(driver)
    stamped: dict[int, np.ndarray] = {}              # pose stamp -> servo_cf force, N
    unstamped: list[Wrench] = []
    arrays: list[Float64MultiArray] = []

    def on_servo_cf(msg: WrenchStamped) -> None:
        force, _, stamp, _ = wrench_stamped_from_msg(msg)
        stamped[stamp] = force

    try:
        poses = driver.create_publisher(PoseStamped, 'measured_cp', 10)
        joy = driver.create_publisher(Joy, 'joy', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        driver.create_subscription(WrenchStamped, 'servo_cf', on_servo_cf, 10)
        driver.create_subscription(Wrench, 'servo_cf_wrench', unstamped.append, 10)
        driver.create_subscription(Float64MultiArray, 'servo_cf_array', arrays.append, 10)
        assert spin_until(executor, lambda: poses.get_subscription_count() == 1
                          and joy.get_subscription_count() == 1, CONNECT_TIMEOUT)
        deadline = time.monotonic() + CONNECT_TIMEOUT
        force = None
        while force is None or not np.allclose(force, [0.0, 0.0, 0.5]):
            assert time.monotonic() < deadline, \
                (f'the driver received {len(stamped)} servo_cf, the best-effort probe '
                 f'{len(probe.by_stamp)}')
            probe.send_feedback((0.0, 0.0, 0.5))
            stamp = probe.next_stamp()
            poses.publish(pose_stamped(np.zeros(3), np.array(IDENTITY), stamp, 'device'))
            spin_until(executor, lambda: stamp in stamped, REPLY_TIMEOUT)
            force = stamped.get(stamp)
        # the driver's reliable poses were heard: answered to the best-effort probe too
        assert spin_until(executor, lambda: stamp in probe.by_stamp, CONNECT_TIMEOUT)
        # the adapters' last message carries the wrench (earlier ones, sent before the feedback
        # was taken, carry zero and may be all that has arrived yet on a loaded machine)
        assert spin_until(executor, lambda: unstamped and arrays
                          and np.allclose(unstamped[-1].force.z, 0.5)
                          and np.allclose(arrays[-1].data, [0.0, 0.0, 0.5]), CONNECT_TIMEOUT)
        assert unstamped[-1].force.z == pytest.approx(0.5)
        np.testing.assert_allclose(arrays[-1].data, [0.0, 0.0, 0.5])
        joy.publish(Joy(buttons=[1]))          # the clutch, from a best-effort publisher
        assert spin_until(executor, lambda: bridge.clutch, CONNECT_TIMEOUT)
    finally:
        executor.remove_node(driver)
        driver.destroy_node()


def test_force_clamp_and_rate_limit_hold(graph):
    # the rate limit is in device time (the probe's stamps advance 1 ms a pose), never running
    # ahead of the bridge's clock by more than max_output_interval (2 ms). (Timeouts of 0.5 s:
    # a stalled exchange must not make the inputs stale, whose ramp runs on the bridge's clock.)
    executor, bridge, probe = graph(peak_force=2.0, continuous_force=0.0, max_force_rate=50.0,
                                    diagnostics_rate=0.0, feedback_timeout=0.5,
                                    pose_timeout=0.5)
    replies = []
    deadline = time.monotonic() + CONNECT_TIMEOUT
    while not replies or replies[-1] is None or _norm(replies[-1].force) < 2.0 - 1e-9:
        assert time.monotonic() < deadline, 'the force did not reach the clamp'
        if len(replies) == 20:
            probe.jump_clock(1.0)
        replies.append(exchange(executor, probe, (0.0, 0.0, 0.0), feedback=(0.0, 0.0, 10.0)))
    for _ in range(10):
        replies.append(exchange(executor, probe, (0.0, 0.0, 0.0), feedback=(0.0, 0.0, 10.0)))
    replies = [r for r in replies if r is not None]
    force = np.array([r.force for r in replies])
    stamps = np.array([r.stamp for r in replies])
    magnitude = np.linalg.norm(force, axis=1)
    assert magnitude.max() <= 2.0 + 1e-9                       # the peak clamp
    # two successive replies differ by at most 50 N/s times the device time between the poses
    # they answer, each command's share at most max_output_interval (2 ms): the jump of a
    # second steps 0.1 N
    steps = np.linalg.norm(np.diff(force, axis=0), axis=1)
    poses = np.diff(np.searchsorted(sorted(probe.sent_at), stamps))   # answered between replies
    assert np.all(steps <= 50.0 * np.minimum(np.diff(stamps) * 1e-9, 0.002 * poses) + 1e-9)
    assert magnitude[0] <= 50.0 * 0.002 + 1e-9
    reached = np.argmax(magnitude >= 2.0 - 1e-9)
    assert reached >= (2.0 - 2 * 50.0 * 0.002) / (50.0 * 0.001) - 1   # a ramp of 38 poses
    # and of 36 ms at least (2 N at 50 N/s less two caps), however fast the exchanges ran
    assert replies[reached].received - probe.sent_at[stamps[0]] >= 2.0 / 50.0 - 2 * 0.002
    np.testing.assert_allclose(force[-1], [0.0, 0.0, 2.0])    # reached, direction kept


def test_an_alternating_simulator_cannot_shake_the_device(graph):
    # a simulator answering every tool pose at once with +-50 N, the sign changing every
    # message, then at 50 Hz, then at 10 Hz of the poses' stamps; the probe, the device, counts
    # what it receives. Every 50 poses it sends 5 at once (the bridge takes the newest: its
    # stamps jump). Each command steps at most 200 N/s * 2 ms; once the travel is used, each
    # swing is held to force_travel_rate's share of a half period, and of the 5 ms more the sign
    # may be seen to hold when feedback arrives a few poses late (without: 6.6 N at 10 Hz).
    # (Timeouts of 0.5 s: a stalled exchange on a loaded machine must not make the inputs stale,
    # whose ramp to zero runs on the bridge's clock.)
    executor, bridge, probe = graph(continuous_force=0.0, diagnostics_rate=0.0,
                                    feedback_timeout=0.5, pose_timeout=0.5)
    simulator = Node('alternating_simulator', context=probe.context)
    executor.add_node(simulator)
    feedback = simulator.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)
    half_period = [0.001]                                   # s of device time

    def answer(msg: PoseStamped) -> None:
        stamp = pose_from_msg(msg)[2]
        sign = 1.0 if int(stamp * 1e-9 / half_period[0] + 1e-6) % 2 == 0 else -1.0
        feedback.publish(wrench_stamped(np.array([0.0, 0.0, 50.0 * sign]), np.zeros(3), stamp,
                                        'scene'))
    simulator.create_subscription(PoseStamped, 'tool_pose', answer, STREAM_QOS)
    limits = SafetyLimits()
    try:
        assert spin_until(executor, lambda: feedback.get_subscription_count() >= 2,
                          CONNECT_TIMEOUT)
        phases = {}
        for half_period[0] in (0.001, 0.01, 0.05):           # 1.5 s of device time each
            first = probe.next_stamp()
            for k in range(1500):
                if k % 50 == 49:
                    for _ in range(4):
                        probe.send_pose((0.0, 0.0, 0.0))
                exchange(executor, probe, (0.0, 0.0, 0.0))
            phases[half_period[0]] = (first, probe.next_stamp())
    finally:
        executor.remove_node(simulator)
        simulator.destroy_node()
    replies = sorted((r for r in probe.replies              # answers to poses, no watchdog's
                      if r.stamp >= phases[0.001][0] and r.stamp in probe.sent_at),
                     key=lambda r: r.stamp)
    force = np.array([r.force for r in replies])
    stamps = np.array([r.stamp for r in replies])
    assert len(replies) >= 3000
    assert np.linalg.norm(force, axis=1).max() <= 3.3 + 1e-9
    steps = np.linalg.norm(np.diff(force, axis=0), axis=1)
    poses = np.diff(np.searchsorted(sorted(probe.sent_at), stamps))   # answered between replies
    assert np.all(steps <= 200.0 * np.minimum(np.diff(stamps) * 1e-9, 0.002 * poses) + 1e-9)
    for period, (first, last) in phases.items():
        steady = (stamps >= first + 300 * 10 ** 6) & (stamps < last)   # the travel is used
        bound = limits.force_travel * math.expm1((period + 0.005) * limits.force_travel_rate
                                                 / limits.force_travel)
        swung = swings(force[steady, 2])[1:-1]
        assert len(swung) and swung.max() <= bound, (period, swung.max(), bound)


def test_bad_poses_and_feedback_change_nothing(graph):
    # (feedback_timeout 0.5 s: on a loaded machine, five exchanges of refused poses outlasted the
    # default 50 ms, and the force went stale)
    executor, bridge, probe = graph(**FAST, feedback_timeout=0.5)
    steady = settle(executor, probe, (0.0, 0.5, 0.0))
    np.testing.assert_allclose(steady.force, [0.0, 0.5, 0.0])
    refused, accepted, settled = [], [], bridge.refused_feedback
    for pose in ({'position': (math.nan, 0.0, 0.0)},
                 {'position': (0.0, math.inf, 0.0)},
                 {'position': (0.0, 0.0, 0.0), 'quaternion': (0.0, 0.0, 0.0, 0.0)},
                 {'position': (0.0, 0.0, 0.0), 'frame': 'world'},
                 {'position': (0.0, 0.0, 0.0), 'stamp': 5}):              # time went back
        reply = exchange(executor, probe, feedback=(0.0, 0.5, 0.0), **pose)
        assert reply is not None, f'{pose} was not answered'
        np.testing.assert_allclose(reply.force, steady.force)            # the last safe wrench
        refused.append(reply.stamp)
    # NaN feedback, feedback whose magnitude overflows, and feedback in another frame, are
    # refused: the force stays
    for feedback in ({'force': (math.nan, 0.0, 0.0)}, {'force': (1.5e308, 1.5e308, 0.0)},
                     {'force': (0.0, 3.0, 0.0), 'frame': 'x'}):
        probe.send_feedback(**feedback)
        reply = exchange(executor, probe, (0.0, 0.0, 0.0))
        np.testing.assert_allclose(reply.force, steady.force)
        accepted.append(reply.stamp)
    # a valid pose (empty frame id: taken as the device frame) gets its tool pose; none came
    # for the refused ones
    accepted.append(exchange(executor, probe, (0.0, 0.0, 0.0), frame='').stamp)
    spin_until(executor, lambda: set(accepted) <= set(probe.tool), REPLY_TIMEOUT)
    assert set(accepted) <= set(probe.tool)
    assert not set(refused) & set(probe.tool)
    assert bridge.refused_poses == 5 and bridge.refused_feedback - settled == 3
    # bytes that are no message at all, then messages whose stamp is not a time (it would not
    # encode again: this stopped the bridge): refused too, and the bridge goes on
    late = pose_stamped(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), 0, 'device')
    late.header.stamp.sec, late.header.stamp.nanosec = 2 ** 31 - 1, 2 ** 32 - 1
    stale = wrench_stamped(np.zeros(3), np.zeros(3), 0, 'scene')
    stale.header.stamp.nanosec = 10 ** 9
    for count, bad in ((6, (b'\x00\x01\x00\x00 not a message',) * 2),
                       (7, (bytes(serialize_message(late)), bytes(serialize_message(stale))))):
        probe.pose_pub.publish(bad[0])
        probe.feedback_pub.publish(bad[1])
        assert spin_until(executor, lambda: bridge.refused_poses == count
                          and bridge.refused_feedback - settled == count - 2, REPLY_TIMEOUT)
    # after poses were stale for pose_timeout, an earlier stamp starts a new timeline (a driver
    # that restarted): accepted
    spin_until(executor, lambda: False, 0.1)
    restarted = exchange(executor, probe, (0.0, 0.0, 0.0), stamp=7).stamp
    assert spin_until(executor, lambda: restarted in probe.tool, REPLY_TIMEOUT)
    assert bridge.refused_poses == 7


def test_feedback_that_answers_no_recent_tool_pose_is_refused(graph):
    # the simulator stamps its feedback with the stamp of the tool pose it answers: feedback
    # stamped before the tool poses of the last feedback_timeout (a replayed recording, an hour
    # ago) or after the latest one (a stamp the bridge never sent) is refused and counted, and
    # the force ramps to zero as if no feedback came
    executor, bridge, probe = graph(**FAST)
    steady = settle(executor, probe, (0.0, 0.0, 1.0))
    np.testing.assert_allclose(steady.force, [0.0, 0.0, 1.0])
    hour = 3600 * 10 ** 9
    for offset in (-hour, hour):
        refused, replies = bridge.refused_feedback, []
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            probe.send_feedback((0.0, 0.0, 3.0), stamp=probe.tool_stamp + offset)
            replies.append(exchange(executor, probe, (0.0, 0.0, 0.0)))
        magnitude = [_norm(r.force) for r in replies if r is not None]
        assert magnitude and max(magnitude) <= 1.0 + 1e-9 and magnitude[-1] == 0.0
        assert bridge.refused_feedback - refused >= len(replies) // 2
        # feedback that answers a tool pose is rendered again
        back = settle(executor, probe, (0.0, 0.0, 1.0))
        np.testing.assert_allclose(back.force, [0.0, 0.0, 1.0])


def test_feedback_follows_a_restarted_driver_and_a_device_without_stamps(graph):
    executor, bridge, probe = graph(**FAST, feedback_timeout=1.0)
    run_for(executor, probe, 0.1, feedback=(0.0, 0.0, 1.0))
    old = probe.tool_stamp
    # the driver restarts: after poses were stale for pose_timeout, its stamps start again from
    # 1 ms; feedback of the old timeline is refused, although it is younger than feedback_timeout
    spin_until(executor, lambda: False, 0.1)
    refused, forces = bridge.refused_feedback, []
    for k in range(1, 30):
        forces.append(_norm(exchange(executor, probe, (0.0, 0.0, 0.0), stamp=k * 10 ** 6).force))
        probe.send_feedback((0.0, 0.0, 2.0), stamp=old)
    assert max(forces) <= 1.0 + 1e-9 and bridge.refused_feedback - refused >= 10
    # the feedback of the new timeline is rendered
    for k in range(30, 60):
        reply = exchange(executor, probe, (0.0, 0.0, 0.0), feedback=(0.0, 0.0, 2.0),
                         stamp=k * 10 ** 6)
    np.testing.assert_allclose(reply.force, [0.0, 0.0, 2.0])
    # a device without stamps (0): the bridge stamps the tool poses with its clock; feedback
    # with those stamps is rendered, feedback stamped 0 is refused

    def unstamped(feedback, stamp=None):
        probe.by_stamp.pop(0, None)
        probe.send_feedback(feedback, stamp=stamp)
        return exchange(executor, probe, (0.0, 0.0, 0.0), stamp=0)
    for _ in range(30):
        reply = unstamped((0.0, 0.0, 0.5))
    np.testing.assert_allclose(reply.force, [0.0, 0.0, 0.5])
    refused = bridge.refused_feedback
    for _ in range(30):
        reply = unstamped((0.0, 0.0, 3.0), stamp=0)
    np.testing.assert_allclose(reply.force, [0.0, 0.0, 0.5])
    assert bridge.refused_feedback - refused >= 10


def test_workspace_clamp_and_jump_limit_over_dds(graph):
    executor, bridge, probe = graph(**FAST, workspace_min=[-0.1, -0.1, -0.1],
                                    workspace_max=[0.1, 0.1, 0.1], max_step=0.02)
    exchange(executor, probe, (0.0, 0.0, 0.0))
    stamps = [exchange(executor, probe, (0.0, 0.0, 5.0)).stamp for _ in range(8)]
    spin_until(executor, lambda: stamps[-1] in probe.tool, REPLY_TIMEOUT)
    z = [probe.tool[s][0][2] for s in stamps if s in probe.tool]
    assert len(z) >= 6
    assert np.all(np.diff([0.0] + z) <= 0.02 + 1e-12)        # the jump is slowed to 2 cm a sample
    assert z[-1] == pytest.approx(0.1)                       # and ends clamped on the box
    assert bridge.jumps >= 4 and bridge.clamped_poses >= 8


@pytest.mark.parametrize('watchdog_rate', [100.0, 200.0])    # the lowest allowed, the default
def test_watchdog_ramps_to_zero_when_device_poses_stop(graph, watchdog_rate):
    # the feedback goes on (it answers the last tool pose, within feedback_timeout): the device
    # poses alone stop, and the watchdog's ramp reaches zero within pose_timeout +
    # stale_ramp_time + 1 / watchdog_rate
    executor, bridge, probe = graph(**dict(FAST, max_force_rate=20.0), pose_timeout=0.05,
                                    stale_ramp_time=0.02, feedback_timeout=1.0,
                                    watchdog_rate=watchdog_rate)
    steady = run_for(executor, probe, 0.2, feedback=(0.0, 0.0, 1.0))[-1]
    np.testing.assert_allclose(steady.force, [0.0, 0.0, 1.0])
    last_pose = time.monotonic()
    count = len(probe.replies)

    sent = [last_pose]

    def keep_feedback_until_zero():         # at 1 kHz, as a simulator would
        if time.monotonic() - sent[-1] >= 0.001:
            probe.send_feedback((0.0, 0.0, 1.0))
            sent.append(time.monotonic())
        return len(probe.replies) > count and not probe.replies[-1].force.any()
    assert spin_until(executor, keep_feedback_until_zero, 2.0)
    assert probe.replies[-1].received <= last_pose + 0.05 + 0.02 + 1 / watchdog_rate + SLACK
    # a ramp, not one jump to zero: no output below the ramp from 1 N at peak_force /
    # stale_ramp_time from when the poses went stale (measured from when the last pose was sent
    # to when each output was received, which allows the bridge more than its due; a tick late
    # on a loaded machine may reach zero at once)
    rate = bridge.safety.limits.peak_force / 0.02
    sent = max(probe.sent_at.values())     # the bridge heard the last pose after this
    for reply in probe.replies[count:]:
        elapsed = max(0.0, reply.received - (sent + 0.05))
        assert np.linalg.norm(reply.force) >= 1.0 - rate * elapsed - 1e-9, (reply, elapsed)


def test_clutch_holds_the_tool_and_releases_it_without_a_jump(graph):
    executor, bridge, probe = graph(**FAST, clutch_button=1)
    assert spin_until(executor, lambda: probe.joy_pub.get_subscription_count() > 0, 5.0)

    def clutch(pressed):
        probe.joy_pub.publish(Joy(buttons=[0, int(pressed)]))
        assert spin_until(executor, lambda: bridge.clutch == pressed, REPLY_TIMEOUT)

    def tool_at(position):
        reply = exchange(executor, probe, position, feedback=(0.0, 0.0, 0.3))
        spin_until(executor, lambda: reply.stamp in probe.tool, REPLY_TIMEOUT)
        return probe.tool[reply.stamp][0], reply.force

    before, force = tool_at((0.01, 0.0, 0.0))
    np.testing.assert_allclose(force, [0.0, 0.0, 0.3])
    clutch(True)
    for x in (0.02, 0.04, 0.06):
        held, force = tool_at((x, 0.01, 0.0))
        np.testing.assert_allclose(held, before, atol=1e-12)
    assert not force.any()                        # disengaged: the force went to zero
    clutch(False)
    after, _ = tool_at((0.06, 0.01, 0.0))
    np.testing.assert_allclose(after, before, atol=1e-12)
    moved, _ = tool_at((0.07, 0.01, 0.0))
    np.testing.assert_allclose(moved - before, [0.01, 0.0, 0.0], atol=1e-12)


def test_diagnostics_report_state(graph):
    executor, bridge, probe = graph(**dict(FAST, diagnostics_rate=50.0))
    statuses = []
    probe.create_subscription(DiagnosticArray, '/diagnostics',
                              lambda m: statuses.extend(m.status), 10)
    run_for(executor, probe, 0.1, feedback=(0.0, 0.2, 0.0))
    assert spin_until(executor, lambda: statuses, 2.0)
    ok = statuses[-1]
    values = {v.key: v.value for v in ok.values}
    assert ok.level == DiagnosticStatus.OK and ok.hardware_id == 'device'
    assert int(values['device_poses']) > 10 and values['emergency_stop'] == 'False'
    assert 0.0 < float(values['force_travel_N']) <= 0.2 + 1e-4     # the 0.2 N step, decaying
    spin_until(executor, lambda: False, 0.1)                      # no poses, no feedback now
    statuses.clear()
    assert spin_until(executor, lambda: statuses, 2.0)
    assert statuses[-1].level == DiagnosticStatus.WARN


def test_parameters_out_of_range_are_refused():
    context = Context()
    rclpy.init(context=context)
    try:
        for name, value in (('scale', 0.0), ('peak_force', 500.0), ('array_adapter', 4),
                            ('watchdog_rate', 50.0),        # too slow to ramp in time
                            ('max_output_interval', 0.05),  # a step of 10 N at 200 N/s
                            ('force_travel_rate', 0.0)):
            with pytest.raises(rclpy.exceptions.InvalidParameterValueException):
                HapticBridge(context=context, parameter_overrides=[Parameter(name, value=value)])
        with pytest.raises(ParameterError, match='offset'):
            HapticBridge(context=context, parameter_overrides=[Parameter('offset', value=[1.0])])
    finally:
        rclpy.shutdown(context=context)


# --- across processes ----------------------------------------------------------------------------

FAKE_SIMULATOR = r'''
import sys
import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from msgs_util.convert import pose_from_msg
from msgs_util.nodes import STREAM_QOS
sys.path.insert(0, 'test')
from support import wrench_stamped
rclpy.init()
node = rclpy.create_node('fake_simulator')
pub = node.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)
force = [float(v) for v in sys.argv[1:4]]
node.create_subscription(        # answers every tool pose at once, stamped like it
    PoseStamped, 'tool_pose',
    lambda m: pub.publish(wrench_stamped(force, [0.0, 0.0, 0.0], pose_from_msg(m)[2], 'scene')),
    STREAM_QOS)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass
finally:
    rclpy.try_shutdown()
'''


def _spawn(processes, args, log: Path) -> subprocess.Popen:
    child = subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=log.open('w'),
                             stderr=subprocess.STDOUT)
    processes.append(child)
    return child


def test_watchdog_zeroes_force_when_the_simulator_process_dies(graph, processes, tmp_path):
    executor, bridge, probe = graph(**FAST, rotation_rpy=YAW_90, feedback_timeout=0.05,
                                    stale_ramp_time=0.02)
    simulator = _spawn(processes, ['-c', FAKE_SIMULATOR, '0.0', '2.0', '0.0'],
                       tmp_path / 'simulator.log')
    connect(executor, probe, subscribers=1)

    def answering_with_force():
        reply = exchange(executor, probe, (0.0, 0.0, 0.0))
        return reply is not None and np.allclose(reply.force, [2.0, 0.0, 0.0])
    assert spin_until(executor, answering_with_force, CONNECT_TIMEOUT), \
        (tmp_path / 'simulator.log').read_text()                      # scene +y = device +x
    count = len(probe.replies)
    simulator.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 10.0
    while simulator.poll() is None and time.monotonic() < deadline:
        exchange(executor, probe, (0.0, 0.0, 0.0))
    run_for(executor, probe, 0.3)
    assert simulator.poll() is not None
    # A reply is computed after its pose was sent: every pose sent later than the last feedback
    # plus timeout plus ramp (plus slack for the two receptions of the feedback) gets zero.
    cutoff = probe.feedback_seen[-1] + 0.05 + 0.02 + SLACK
    after = [r for r in probe.replies[count:] if probe.sent_at[r.stamp] > cutoff]
    assert len(after) >= 5
    assert all(not r.force.any() for r in after), [r.force for r in after if r.force.any()]
    assert not probe.replies[-1].force.any()


def test_bridge_process_emergency_stop_and_zero_wrench_on_shutdown(processes, tmp_path):
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    probe = Probe(context)
    executor.add_node(probe)
    try:
        bridge = _spawn(processes, ['-m', 'haptic_bridge.bridge_node', '--ros-args',
                                    '--params-file', str(REPO / 'config' / 'bridge.yaml'),
                                    '-p', 'max_force_rate:=1000.0', '-p', 'diagnostics_rate:=0.0'],
                        tmp_path / 'bridge.log')

        def log():
            return (tmp_path / 'bridge.log').read_text()
        connect(executor, probe)
        # config/bridge.yaml: identity rotation, a 3.3 N peak
        replies = run_for(executor, probe, 0.3, feedback=(0.0, 5.0, 0.0))
        np.testing.assert_allclose(replies[-1].force, [0.0, 3.3, 0.0], err_msg=log())

        client = probe.create_client(Trigger, '/haptic_bridge/emergency_stop')
        reset = probe.create_client(Trigger, '/haptic_bridge/reset')
        assert client.wait_for_service(timeout_sec=10.0) and reset.wait_for_service(10.0)
        future = client.call_async(Trigger.Request())
        assert spin_until(executor, future.done, 5.0) and future.result().success
        stopped = run_for(executor, probe, 0.1, feedback=(0.0, 5.0, 0.0))
        assert stopped and all(not r.force.any() for r in stopped)
        future = reset.call_async(Trigger.Request())
        assert spin_until(executor, future.done, 5.0) and future.result().success
        replies = run_for(executor, probe, 0.2, feedback=(0.0, 5.0, 0.0))
        np.testing.assert_allclose(replies[-1].force, [0.0, 3.3, 0.0])

        # SIGINT while force is rendered: the last wrench the bridge sends is zero
        bridge.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10.0
        while bridge.poll() is None and time.monotonic() < deadline:
            probe.send_feedback((0.0, 5.0, 0.0))
            probe.send_pose((0.0, 0.0, 0.0))
            spin_until(executor, lambda: False, 0.002)
        assert bridge.poll() == 0, log()
        spin_until(executor, lambda: False, 0.3)
        assert probe.replies[-1].frame == 'device'
        assert not probe.replies[-1].force.any(), log()
        assert any(r.force.any() for r in probe.replies[-50:-1])
    finally:
        executor.remove_node(probe)
        probe.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
