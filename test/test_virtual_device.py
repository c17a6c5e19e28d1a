"""virtual_device: the probing pattern and hand model (pure), and the closed loop over real DDS."""
from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from support import spin_until, wrench_stamped, wrench_stamped_from_msg

from haptic_anatomy.demo.probe import node_parameters, probe_target
from haptic_anatomy.simulator_node import default_scene
from haptic_bridge.bridge_node import HapticBridge
from haptic_bridge.mapping import DeviceMapping
from haptic_bridge.virtual_device import (IDENTITY, HandModel, ProbingPattern, TrajectoryPattern,
                                          VirtualDevice, VirtualDeviceError, command_share)
from msgs_util.convert import pose_from_msg
from msgs_util.nodes import COMMAND_QOS, STREAM_QOS, ParameterError, with_deadline
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.headless.trajectory import TrajectoryError, read_trajectory

REPO = Path(__file__).resolve().parents[1]


def test_pattern_presses_holds_releases_and_rests():
    pattern = ProbingPattern(target=(0.01, 0.02, 0.03), direction=(0.0, -2.0, 0.0),
                             approach=0.01, depth=0.004, press_time=1.0, hold_time=0.5,
                             release_time=0.8, rest_time=0.2, cycles=2)
    down = np.array([0.0, -1.0, 0.0])
    target = np.array([0.01, 0.02, 0.03])
    p, v, q = pattern.setpoint(0.0)
    np.testing.assert_allclose(p, target - 0.01 * down)
    np.testing.assert_allclose(v, 0.0)
    np.testing.assert_array_equal(q, [0.0, 0.0, 0.0, 1.0])
    p, v, _ = pattern.setpoint(0.5)                  # half way down, at the top speed
    np.testing.assert_allclose(p, target + (0.004 - 0.01) / 2 * down)
    np.testing.assert_allclose(v, 0.014 * np.pi / 2 * down)
    for t in (1.0, 1.2, 1.49):                    # holding at the deepest point
        np.testing.assert_allclose(pattern.setpoint(t)[0], target + 0.004 * down, atol=1e-12)
    p, v, _ = pattern.setpoint(1.5 + 0.4)         # half way up
    np.testing.assert_allclose(p, target + (0.004 - 0.01) / 2 * down, atol=1e-12)
    assert v @ down < 0
    np.testing.assert_allclose(pattern.setpoint(2.4)[0], target - 0.01 * down)   # resting
    np.testing.assert_allclose(pattern.setpoint(2.5 + 1.2)[0], pattern.setpoint(1.2)[0])
    np.testing.assert_allclose(pattern.setpoint(10.0)[0], target - 0.01 * down)  # done
    # the speed is the derivative of the position
    t, h = 0.3, 1e-6
    np.testing.assert_allclose(pattern.setpoint(t)[1],
                               (pattern.setpoint(t + h)[0] - pattern.setpoint(t - h)[0]) / (2 * h),
                               atol=1e-6)


@pytest.mark.parametrize('kwargs', [{'direction': (0.0, 0.0, 0.0)}, {'press_time': 0.0},
                                    {'depth': -0.01}])
def test_bad_patterns_are_refused(kwargs):
    with pytest.raises(VirtualDeviceError):
        ProbingPattern(**kwargs)


TRAJECTORY = '''t,x,y,z,qx,qy,qz,qw
1.0,0,0,10,0,0,0,1
1.5,0,0,0,0,0,0,1
2.0,4,0,0,0,0,0.7071068,0.7071068
'''


def test_trajectory_pattern_interpolates_holds_and_loops(tmp_path):
    path = tmp_path / 'traj.csv'
    path.write_text(TRAJECTORY)
    pattern = TrajectoryPattern(read_trajectory(path, 'mm'))
    p, v, q = pattern.setpoint(0.0)                 # time runs from the first row
    np.testing.assert_allclose(p, [0.0, 0.0, 0.01])
    p, v, _ = pattern.setpoint(0.25)
    np.testing.assert_allclose(p, [0.0, 0.0, 0.005])
    np.testing.assert_allclose(v, [0.0, 0.0, -0.02])   # 10 mm in 0.5 s
    p, v, q = pattern.setpoint(5.0)                 # held at the end
    np.testing.assert_allclose(p, [0.004, 0.0, 0.0])
    np.testing.assert_allclose(v, 0.0)
    np.testing.assert_allclose(q, [0.0, 0.0, 0.7071068, 0.7071068], atol=1e-6)
    looped = TrajectoryPattern(read_trajectory(path, 'mm'), loop=True)
    np.testing.assert_allclose(looped.setpoint(1.0 + 0.25)[0], [0.0, 0.0, 0.005])


def test_hand_model_settles_where_spring_and_device_force_balance():
    hand = HandModel(mass=0.1, stiffness=200.0, damping=6.0, position=np.zeros(3))
    force = np.array([0.0, 1.0, 0.0])             # N, the device pushes up
    for _ in range(3000):                         # 3 s at 1 kHz
        hand.step(np.zeros(3), np.zeros(3), force, 0.001)
    np.testing.assert_allclose(hand.position, [0.0, 1.0 / 200.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(hand.velocity, 0.0, atol=1e-7)
    with pytest.raises(VirtualDeviceError):
        HandModel(mass=0.0, stiffness=1.0, damping=0.0, position=np.zeros(3))


@pytest.mark.parametrize('mass, stiffness, damping', [
    (0.1, 200.0, 6.0),          # the defaults
    (1e-3, 4000.0, 0.0),        # undamped: the limit is 2 sqrt(m / k) = 1 ms
    (1e-3, 1.0, 10.0),          # damping-bound: 2 c dt < 4 m
    (1e-3, 10000.0, 6.0),       # both
    (10.0, 1e5, 100.0)])
def test_hand_model_step_limit_is_where_its_free_response_turns_unstable(mass, stiffness, damping):
    """Semi-implicit Euler of m x'' = -k x - c v: bounded at 0.97 max_dt, blows up at 1.03."""
    hand = HandModel(mass, stiffness, damping, position=np.zeros(3))
    limit = hand.max_dt
    assert limit == pytest.approx((np.sqrt(damping ** 2 + 4 * mass * stiffness) - damping)
                                  / stiffness, rel=1e-9)     # the root of k h^2 + 2 c h = 4 m
    if damping == 0.0:
        assert limit == pytest.approx(2 * np.sqrt(mass / stiffness), rel=1e-12)
    for factor, stable in ((0.97, True), (1.03, False)):
        hand.reset(np.array([1e-3, 0.0, 0.0]))
        peak = 0.0
        with np.errstate(over='ignore', invalid='ignore'):
            for _ in range(1000):
                x = hand.step(np.zeros(3), np.zeros(3), np.zeros(3), factor * limit)[0]
                peak = max(peak, abs(x)) if np.isfinite(x) else np.inf
        if stable:
            assert peak < 5e-3, (factor, peak)              # 1 mm start: bounded
        else:
            assert peak > 1e3, (factor, peak)               # a kilometre: diverged


@pytest.mark.parametrize('mass, stiffness, damping', [
    (0.001, 10000.0, 6.0),      # the review's case: 447 resets in 2.4 s, 53 mm jumps
    (0.001, 2100.0, 1.0)])      # just outside: max_dt 0.984 ms at 1 kHz
def test_virtual_device_refuses_a_hand_its_integrator_cannot_hold(mass, stiffness, damping):
    limit = HandModel(mass, stiffness, damping, position=np.zeros(3)).max_dt    # s
    context = Context()
    rclpy.init(context=context)
    try:
        # (no `as`: the exception's traceback would keep the half-made node on the graph)
        with pytest.raises(ParameterError, match=rf'hand_mass .*hand_stiffness .*hand_damping '
                           rf'.*rate .*step of 1 ms .*= {limit * 1e3:.3g} ms'):
            VirtualDevice(context=context, parameter_overrides=[
                Parameter('hand_mass', value=mass), Parameter('hand_stiffness', value=stiffness),
                Parameter('hand_damping', value=damping)])
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.parametrize('hand', [{}, {'hand_mass': 0.001, 'hand_stiffness': 1900.0,
                                       'hand_damping': 1.0}],    # max_dt 1.017 ms at 1 kHz
                         ids=['defaults', 'just_inside'])
def test_virtual_device_runs_a_hand_inside_the_limit_smoothly(hand):
    """The stylus follows the pattern (20 mm above to 10 mm below the target) with no reset, in
    steps of the pattern's: at most 0.16 mm a tick (30 mm in a 0.3 s half cosine, on the device's
    clock however late its timer runs); an unstable hand jumps by up to 5 cm (max_deviation) in
    most ticks."""
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    listener = Node('listener', context=context)
    z = []
    listener.create_subscription(PoseStamped, 'measured_cp', lambda m: z.append(m.pose.position.z),
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
    nodes = [listener]
    timing = {'press_time': 0.3, 'hold_time': 0.2, 'release_time': 0.3, 'rest_time': 0.2}
    try:
        executor.add_node(listener)
        device = VirtualDevice(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in (hand | timing).items()])
        nodes.append(device)
        executor.add_node(device)
        # one cycle on the device's clock (1 ms a pose), and its poses heard
        assert spin_until(executor, lambda: device.published >= 1200 and len(z) > 300, 60.0)
    finally:
        close(executor, nodes, context)
    assert device.resets == 0
    assert len(z) > 300
    assert np.mean(np.abs(np.diff(z)) > 5e-4) < 0.02
    assert min(z) < -0.008 and max(z) > 0.018


def test_configured_press_reaches_the_default_scene_liver_as_the_demo_probe_does():
    """config/virtual_device.yaml's fixed target, through config/bridge.yaml (what the launch file
    loads, without config/demo.yaml), is where the demo's probe computation puts the tool on the
    current default scene's liver; at rest the tool is clear of tissue, pressed it is in the
    liver and no other organ."""
    params = node_parameters([REPO / 'config' / name for name in
                              ('simulator.yaml', 'bridge.yaml', 'virtual_device.yaml')])
    device, radius = params['virtual_device'], params['simulator']['tool_radius']
    mapping = DeviceMapping.from_parameters(params['haptic_bridge'])
    model = model_for_scene(default_scene())
    direction = mapping.matrix @ np.asarray(device['press_direction'])   # scene, unit
    touch = probe_target(model, 'liver', direction, radius)
    target = mapping.map_pose(np.asarray(device['target']), IDENTITY)[0]
    np.testing.assert_allclose(target, touch, atol=1e-3)    # scene metres
    rest = target - mapping.scale * device['approach'] * direction
    deepest = target + mapping.scale * device['depth'] * direction
    tissue = np.vstack([model.rest_positions, model.hard_vertices])
    assert np.linalg.norm(tissue - rest, axis=1).min() > radius
    pressed = np.linalg.norm(model.rest_positions - deepest, axis=1) < radius
    assert pressed.any()
    assert set(model.particle_organ[pressed].tolist()) == {model.organ_index('liver')}
    assert mapping.scale * device['depth'] >= 0.005     # in by 5 mm or more at the deepest point


class Wall(Node):
    """A stand-in simulator: a flat wall at scene y = 0, pushing the tool back out along +y."""

    STIFFNESS = 500.0   # N/m, scene frame

    def __init__(self, context: Context) -> None:
        super().__init__('wall', context=context)
        self.pub = self.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)
        self.clock: Callable[[], float] = time.monotonic     # s, the time messages are taken at
        self.stylus: list[tuple[float, float]] = []    # (s, device y m)
        self.device_force: list[tuple[float, float]] = []
        self.create_subscription(PoseStamped, 'tool_pose', self._on_tool, STREAM_QOS)
        self.create_subscription(PoseStamped, 'measured_cp', self._on_stylus, STREAM_QOS)
        self.create_subscription(WrenchStamped, 'servo_cf', self._on_device_force, STREAM_QOS)

    def _on_tool(self, msg: PoseStamped) -> None:
        p, _, stamp, _ = pose_from_msg(msg)
        force = np.array([0.0, self.STIFFNESS * max(0.0, -p[1]), 0.0])
        self.pub.publish(wrench_stamped(force, np.zeros(3), stamp, 'scene'))

    def _on_stylus(self, msg: PoseStamped) -> None:
        self.stylus.append((self.clock(), msg.pose.position.y))

    def _on_device_force(self, msg: WrenchStamped) -> None:
        self.device_force.append((self.clock(), wrench_stamped_from_msg(msg)[0][1]))


def close(executor: EventsExecutor, nodes: list[Node], context: Context) -> None:
    """Remove and destroy the nodes, then end the executor and the context."""
    for node in nodes:
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)


def test_virtual_device_plays_a_trajectory_open_loop(tmp_path):
    path = tmp_path / 'traj.csv'
    path.write_text(TRAJECTORY)
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    listener = Node('listener', context=context)
    poses = []
    listener.create_subscription(PoseStamped, 'measured_cp',
                                 lambda m: poses.append(pose_from_msg(m)), STREAM_QOS)
    nodes = [listener]
    try:
        executor.add_node(listener)
        with pytest.raises(TrajectoryError, match='missing.csv'):
            VirtualDevice(context=context, parameter_overrides=[
                Parameter('trajectory', value=str(tmp_path / 'missing.csv'))])
        device = VirtualDevice(context=context, parameter_overrides=[
            Parameter('trajectory', value=str(path)), Parameter('trajectory_units', value='mm'),
            Parameter('hand_model', value=False), Parameter('device_frame', value='stylus')])
        nodes.append(device)
        executor.add_node(device)
        spin_until(executor, lambda: len(poses) > 50 and poses[-1][0][0] >= 0.004, 60.0)
    finally:
        close(executor, nodes, context)
    positions = np.array([p for p, _, _, _ in poses])
    assert {frame for _, _, _, frame in poses} == {'stylus'}
    # every pose lies on the two segments: down the z axis, then along x at z = 0
    on_path = ((np.abs(positions[:, 0]) < 1e-12) & (positions[:, 2] <= 0.01 + 1e-12)) | \
        (np.abs(positions[:, 2]) < 1e-12) & (positions[:, 0] <= 0.004 + 1e-12)
    assert on_path.all() and np.all(np.abs(positions[:, 1]) < 1e-12)
    np.testing.assert_allclose(positions[-1], [0.004, 0.0, 0.0])
    np.testing.assert_allclose(poses[-1][1], [0.0, 0.0, 0.7071068, 0.7071068], atol=1e-6)


def test_closed_loop_through_the_hand_settles_at_the_analytic_equilibrium():
    """Virtual device (hand model) -> bridge (config/bridge.yaml: scale 2) -> wall -> back.

    At the deepest set-point s = -5 mm (device frame), the hand spring k_h = 200 N/m pulls the
    stylus down and the wall pushes it up with k_w = 500 N/m per scene metre, i.e. scale * k_w
    = 1000 N/m per device metre: y = k_h s / (k_h + scale k_w) = -0.833 mm, F = 0.833 N.
    """
    context = Context()
    rclpy.init(context=context, args=[
        '--ros-args', '--params-file', str(REPO / 'config' / 'bridge.yaml'),
        '--params-file', str(REPO / 'config' / 'virtual_device.yaml')])
    executor = EventsExecutor(context=context)
    overrides = {'target': [0.0, 0.0, 0.0], 'approach': 0.005, 'depth': 0.005,
                 'press_time': 0.3, 'hold_time': 1.2, 'release_time': 0.3, 'rest_time': 0.2,
                 'cycles': 1}
    bridge = HapticBridge(context=context)
    wall = Wall(context)
    nodes = [bridge, wall]
    try:
        for node in nodes:
            executor.add_node(node)
        assert spin_until(executor, lambda: wall.pub.get_subscription_count() > 0, 10.0)
        device = VirtualDevice(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        nodes.append(device)
        executor.add_node(device)
        # times on the device's clock (1 ms a pose): the pattern's, however loaded the machine
        start, wall.clock = 0.0, lambda: device.published * 1e-3
        assert spin_until(executor, lambda: device.published >= 2200, 60.0)
        summary = device.latency_summary()
    finally:
        close(executor, nodes, context)
    assert bridge.mapping.scale == 2.0               # config/bridge.yaml was loaded
    assert device.resets == 0
    assert summary['answered_fraction'] >= 0.8, summary
    stylus = np.array(wall.stylus)
    force = np.array(wall.device_force)
    hold = (stylus[:, 0] > start + 0.3 + 0.7) & (stylus[:, 0] < start + 0.3 + 1.2)
    held_force = force[(force[:, 0] > start + 1.0) & (force[:, 0] < start + 1.5), 1]
    assert hold.sum() > 100 and len(held_force) > 100
    y = stylus[hold, 1]
    assert np.mean(y) == pytest.approx(-0.005 * 200 / 1200, rel=0.1)
    assert np.std(y) < 0.05 * 0.005 * 200 / 1200        # settled, not oscillating
    assert np.mean(held_force) == pytest.approx(1000 * 0.005 * 200 / 1200, rel=0.1)  # pushes up
    assert np.abs(force[:, 1]).max() <= 3.3 + 1e-9
    # released and resting above the wall: no force
    assert np.all(np.abs(force[force[:, 0] > start + 2.05, 1]) < 1e-9)


def test_command_share_holds_then_ramps_linearly_to_zero():
    assert command_share(0.0, 0.05, 0.02) == command_share(0.05, 0.05, 0.02) == 1.0
    assert command_share(0.06, 0.05, 0.02) == pytest.approx(0.5)
    assert command_share(0.07, 0.05, 0.02) == command_share(5.0, 0.05, 0.02) == 0.0
    assert command_share(0.0501, 0.05, 0.0) == 0.0                  # no ramp: a step
    assert command_share(np.inf, 0.05, 0.02) == 0.0                 # no command yet


def test_applied_force_ramps_to_zero_when_commands_stop():
    """A stand-in bridge offers servo_cf with the bridge's deadline (20 ms) at about 1 kHz, then
    stops: the device applies each command until it is command_timeout (40 ms) old, ramps it down
    over command_ramp_time (20 ms), is at zero 60-100 ms after the last one, and counts the missed
    QoS deadline (40 ms, requested)."""
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    bridge = Node('bridge_stand_in', context=context)
    servo = bridge.create_publisher(WrenchStamped, 'servo_cf', with_deadline(COMMAND_QOS, 0.02))
    nodes = [bridge]
    command = wrench_stamped(np.array([0.0, 2.0, 0.0]), np.zeros(3), 0, 'device')
    try:
        executor.add_node(bridge)
        device = VirtualDevice(context=context, parameter_overrides=[
            Parameter('hand_model', value=False)])
        nodes.append(device)
        executor.add_node(device)
        assert not device.applied_force.any()                     # nothing commanded yet

        def commanded():
            servo.publish(command)
            return np.array_equal(device.applied_force, [0.0, 2.0, 0.0])
        assert spin_until(executor, commanded, 30.0)
        end = time.monotonic() + 0.3                              # 0.3 s of fresh commands
        while time.monotonic() < end:
            servo.publish(command)
            spin_until(executor, lambda: False, 0.001)
        fresh = device.applied_force.copy()
        missed = device.deadlines_missed
        trace = []                                                # (s, N) after the last command

        def released():
            trace.append((time.monotonic(), device.applied_force[1]))
            return not np.isnan(device.released_at) and device.deadlines_missed > missed
        assert spin_until(executor, released, 5.0)
        spin_until(executor, lambda: False, 0.2)
    finally:
        close(executor, nodes, context)
    np.testing.assert_array_equal(fresh, [0.0, 2.0, 0.0])
    assert 0.06 <= device.released_at - device.command_time <= 0.1
    forces = np.array([f for _, f in trace])
    assert np.all(np.diff(forces) <= 0.0) and np.all(forces >= 0.0)    # down, never back
    assert not device.applied_force.any()
