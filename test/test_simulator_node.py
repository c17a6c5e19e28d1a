"""The simulator node over real DDS, on a small scene of two soft blocks: in one process (the node
and a probe in one executor) and across processes (the node as a child process)."""
from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import rclpy.exceptions
import trimesh
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from support import pose_stamped, spin_until, wrench_stamped_from_msg
from visualization_msgs.msg import Marker, MarkerArray

from haptic_anatomy.simulator_node import Simulator
from msgs_util.convert import point_cloud_arrays, stamp_ns
from msgs_util.nodes import EVENT_LOG_QOS, EVENT_QOS, LATCHED_QOS, RECORD_QOS, STREAM_QOS
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.tools import ToolConfigError
from soft_tissue_sim.physics.engine import EngineConfigError
from soft_tissue_sim.resources import default_scene

REPO = Path(__file__).resolve().parents[1]
IDENTITY = (0.0, 0.0, 0.0, 1.0)
#: Generous bounds for a loaded 2-core machine (s).
CONNECT_TIMEOUT, REPLY_TIMEOUT = 30.0, 1.0
#: s, for an answer that is due (the wait ends when it comes): a loaded machine can take seconds
ANSWER_TIMEOUT = 10.0
#: Hz, tool poses sent by the probe
POSE_RATE = 1000.0

#: Two 4 x 4 x 2 cm blocks side by side on the plane z = 0 (their bottoms fixed), tops at z = 2 cm.
SCENE = '''
name: two_blocks
frame_id: scene
gravity: [0.0, 0.0, -9.8]
organs:
  - name: left
    source: {mesh: left.stl}
    material: {E: 10000.0, rho: 1000.0, zeta: 0.3, beta: 0.0}
    resolution: 0.005
    color: [0.8, 0.2, 0.2]
    anchors: [{plane: {point: [0, 0, 0], normal: [0, 0, 1]}, distance: 0.001}]
  - name: right
    source: {mesh: right.stl}
    material: {E: 20000.0, rho: 1000.0, zeta: 0.3, beta: 0.0}
    resolution: 0.005
    color: [0.2, 0.2, 0.8]
    anchors: [{plane: {point: [0, 0, 0], normal: [0, 0, 1]}, distance: 0.001}]
'''
TOOL_RADIUS = 0.008
LEFT_TOP = np.array([-0.03, 0.0, 0.02])          # top centre of the left block
ABOVE = LEFT_TOP + [0.0, 0.0, 0.03]              # 2.2 cm clear of it
PRESSED = LEFT_TOP + [0.0, 0.0, TOOL_RADIUS - 0.006]    # 6 mm deep
SHALLOW = LEFT_TOP + [0.0, 0.0, TOOL_RADIUS - 0.003]    # 3 mm deep


def write_scene(folder: Path) -> Path:
    """The two-block scene (YAML and its two STL meshes) in ``folder``; returns the YAML path."""
    for name, x in (('left', -0.03), ('right', 0.03)):
        box = trimesh.creation.box((0.04, 0.04, 0.02))
        box.apply_translation((x, 0.0, 0.01))
        box.export(folder / f'{name}.stl')
    path = folder / 'scene.yaml'
    path.write_text(SCENE)
    return path


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Path:
    return write_scene(tmp_path_factory.mktemp('two_blocks'))


class Probe(Node):
    """Stands in for the bridge (tool poses out, feedback in) and for RViz (tissue state in)."""

    def __init__(self, context: Context) -> None:
        super().__init__('probe', context=context)
        self.pose_pub = self.create_publisher(PoseStamped, 'tool_pose', STREAM_QOS)
        self.feedback: dict[int, list[tuple[np.ndarray, str]]] = {}   # stamp -> replies
        self.last_feedback: tuple[np.ndarray, int] | None = None
        self.clouds: list[PointCloud2] = []
        self.surfaces: list[MarkerArray] = []
        self.diagnostics: list[dict[str, str]] = []
        self.steps: list[tuple[np.ndarray, int]] = []     # physics_step: (force, stamp)
        self.events: list[dict] = []
        self.sent: set[int] = set()                       # stamps of the poses sent
        self.create_subscription(WrenchStamped, 'feedback_wrench', self._on_feedback,
                                 STREAM_QOS)
        self.create_subscription(WrenchStamped, 'physics_step', self._on_step, RECORD_QOS)
        self.create_subscription(String, 'simulator_events',
                                 lambda m: self.events.append(json.loads(m.data)), EVENT_LOG_QOS)
        self.create_subscription(PointCloud2, 'particles', self.clouds.append, STREAM_QOS)
        self.create_subscription(MarkerArray, 'organ_surfaces', self.surfaces.append,
                                 STREAM_QOS)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 EVENT_QOS)
        self.triggers = {name: self.create_client(Trigger, f'/simulator/{name}')
                         for name in ('reset', 'pause', 'resume')}

    def _on_feedback(self, msg: WrenchStamped) -> None:
        force, _, stamp, frame = wrench_stamped_from_msg(msg)
        self.feedback.setdefault(stamp, []).append((force, frame))
        self.last_feedback = (force, stamp)

    def _on_step(self, msg: WrenchStamped) -> None:
        force, _, stamp, frame = wrench_stamped_from_msg(msg)
        assert frame == 'scene'
        self.steps.append((force, stamp))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith('simulator'):
                self.diagnostics.append({v.key: v.value for v in status.values} |
                                        {'level': status.level, 'message': status.message})

    def send_pose(self, position, quaternion=IDENTITY, frame='scene') -> int:
        stamp = time.time_ns()
        self.sent.add(stamp)
        self.pose_pub.publish(pose_stamped(np.asarray(position, float),
                                           np.asarray(quaternion, float), stamp, frame))
        return stamp


def exchange(executor, probe: Probe, position, **pose) -> np.ndarray | None:
    """Send one tool pose; spin until the feedback answering it arrives (its force, or None)."""
    stamp = probe.send_pose(position, **pose)
    spin_until(executor, lambda: stamp in probe.feedback, REPLY_TIMEOUT)
    replies = probe.feedback.get(stamp)
    return None if replies is None else replies[0][0]


def move(executor, probe: Probe, start, end, seconds: float) -> list[np.ndarray]:
    """Poses at POSE_RATE from ``start`` to ``end`` (straight over the first 60 %, then held at
    ``end``) for ``seconds``; returns the forces that answered them, in order.

    Paced, not lock-step: between poses the executor waits with the GIL released, so that the
    simulator's physics thread in this process gets it (a busy loop here would starve it)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    t0 = time.monotonic()
    stamps = []
    while (t := time.monotonic() - t0) < seconds:
        s = min(1.0, t / (0.6 * seconds))
        stamps.append(probe.send_pose(start + s * (end - start)))
        next_pose = t0 + len(stamps) / POSE_RATE
        while (wait := next_pose - time.monotonic()) > 0:
            executor.spin_once(timeout_sec=wait)
    spin_until(executor, lambda: stamps[-1] in probe.feedback, ANSWER_TIMEOUT)
    return [probe.feedback[s][0][0] for s in stamps if s in probe.feedback]


def call(executor, probe: Probe, name: str) -> Trigger.Response:
    client = probe.triggers[name]
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(Trigger.Request())
    assert spin_until(executor, future.done, 5.0)
    return future.result()


def next_cloud(executor, probe: Probe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    count = len(probe.clouds)
    assert spin_until(executor, lambda: len(probe.clouds) > count, 2.0)
    return point_cloud_arrays(probe.clouds[-1])


@pytest.fixture
def graph(scene):
    """(executor, simulator, probe, model) in a private context: the probe connected, the tool
    above the tissue, the tissue settled under gravity."""
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    simulator = Simulator(context=context, parameter_overrides=[
        Parameter('scene', value=str(scene)), Parameter('tool_radius', value=TOOL_RADIUS),
        Parameter('diagnostics_rate', value=20.0)])
    probe = Probe(context)
    for node in (simulator, probe):
        executor.add_node(node)
    deadline = time.monotonic() + CONNECT_TIMEOUT
    while exchange(executor, probe, ABOVE) is None:
        assert time.monotonic() < deadline, 'the simulator did not answer'
    move(executor, probe, ABOVE, ABOVE, 0.3)
    yield executor, simulator, probe, model_for_scene(scene)
    for node in (simulator, probe):
        executor.remove_node(node)
        node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)


# --- in one process ------------------------------------------------------------------------------

def test_pressing_down_pushes_the_tool_up_and_out_of_contact_the_force_is_zero(graph):
    executor, simulator, probe, _ = graph
    free = move(executor, probe, ABOVE, ABOVE, 0.1)
    assert free and all(not f.any() for f in free)                   # exactly zero
    shallow = steady(move(executor, probe, ABOVE, SHALLOW, 0.8))
    pressing = move(executor, probe, SHALLOW, PRESSED, 0.8)
    force = steady(pressing)
    assert force[2] > 0.1, force                                    # pushes the hand up (+z)
    assert force[2] > 3.0 * math.hypot(force[0], force[1]), force
    assert 0.0 < shallow[2] < force[2] / 1.2, (shallow, force)      # deeper pushes harder
    lifted = move(executor, probe, PRESSED, ABOVE, 0.5)
    assert not lifted[-1].any(), lifted[-1]
    # every pose sent was answered, in the scene frame
    assert len(probe.feedback) >= len(free) + len(pressing) + len(lifted)
    assert {frame for replies in probe.feedback.values() for _, frame in replies} == {'scene'}


def test_each_physics_step_is_published_with_the_stamp_of_its_pose(graph):
    executor, simulator, probe, model = graph
    probe.steps.clear()
    probe.clouds.clear()
    for position in (ABOVE, PRESSED):
        start = len(probe.steps)
        forces = move(executor, probe, ABOVE, position, 0.4)
        deadline = time.monotonic() + 5.0     # a loaded machine: held there for more steps
        while len(probe.steps) - start < 200 and time.monotonic() < deadline:
            forces += move(executor, probe, position, position, 0.1)
        steps = probe.steps[start:]
        assert len(steps) >= 200                              # the physics ran meanwhile
        assert {stamp for _, stamp in steps} <= probe.sent    # each step names a pose sent
        if position is ABOVE:
            assert all(not f.any() for f, _ in steps)         # exactly zero out of contact
    assert steps[-1][0][2] > 0.1                              # the last press pushes up
    np.testing.assert_allclose(steps[-1][0], forces[-1], rtol=0.3, atol=0.02)
    # the particles show the step of a pose, and which particles the tool holds: of the left block
    positions, organs, held = next_cloud(executor, probe)
    assert stamp_ns(probe.clouds[-1].header.stamp) in {stamp for _, stamp in probe.steps}
    assert held.sum() >= 3 and set(organs[held]) == {0}
    distance = np.linalg.norm(positions[held] - PRESSED, axis=1)
    np.testing.assert_allclose(distance, TOOL_RADIUS, atol=1e-5)   # on the tool's surface


def steady(forces: list[np.ndarray]) -> np.ndarray:
    """Mean of the last fifth of a press's forces (held still; the contact set flickers)."""
    return np.mean(forces[-max(1, len(forces) // 5):], axis=0)


def press(executor, probe: Probe, load: float = 0.1, seconds: float = 8.0) -> np.ndarray:
    """Press from ABOVE to PRESSED in 0.8 s, then hold there until the steady feedback force
    exceeds ``load`` N upward and has settled (within 10% over 0.3 s), or ``seconds`` have
    passed; returns the steady force. The physics runs at what the machine's load leaves it
    (a busy machine presses in more wall time)."""
    force = steady(move(executor, probe, ABOVE, PRESSED, 0.8))
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        held = steady(move(executor, probe, PRESSED, PRESSED, 0.3))
        settled = abs(held[2] - force[2]) <= 0.1 * abs(held[2])
        force = held
        if force[2] > load and settled:
            break
    return force


def test_bad_tool_poses_change_nothing(graph):
    executor, simulator, probe, _ = graph
    before = press(executor, probe)
    assert before[2] > 0.1
    tool = simulator.tool_pose
    np.testing.assert_array_equal(tool.position, PRESSED)
    refused = simulator.refused_poses
    bad = []
    for pose in ({'position': (math.nan, 0.0, 0.02)}, {'position': (0.0, math.inf, 0.0)},
                 {'position': PRESSED, 'quaternion': (0.0, 0.0, 0.0, 0.0)},
                 {'position': ABOVE, 'frame': 'world'},
                 {'position': (1e300, 1e300, 1e300)}):      # finite: it was answered with NaN
        bad.append(probe.send_pose(**pose))      # one at a time: the queue is one deep
        spin_until(executor, lambda: simulator.refused_poses > refused + len(bad) - 1,
                   REPLY_TIMEOUT)
    probe.pose_pub.publish(b'\x00\x01\x00\x00 not a pose')      # bytes of no message at all
    spin_until(executor, lambda: simulator.refused_poses > refused + 5, REPLY_TIMEOUT)
    assert simulator.refused_poses == refused + 6
    assert simulator.tool_pose is tool           # the tool stays where it was
    spin_until(executor, lambda: False, 0.1)     # the physics goes on at the last valid pose
    assert not set(bad) & set(probe.feedback)    # no answer to a refused pose
    assert probe.last_feedback[1] == max(probe.feedback)
    assert probe.steps[-1][1] == max(probe.feedback)    # the physics goes on at the last one
    after = steady(move(executor, probe, PRESSED, PRESSED, 0.3))
    np.testing.assert_allclose(after, before, rtol=0.25, atol=0.02)


def test_pause_freezes_the_tissue_reset_goes_back_to_rest_resume_goes_on(graph):
    executor, simulator, probe, model = graph
    pressed = press(executor, probe)
    assert call(executor, probe, 'pause').success and simulator.paused
    held = exchange(executor, probe, PRESSED)
    deformed, organs, _ = next_cloud(executor, probe)
    # while paused: nothing moves; the frozen tissue pushes as it did where the tool was, the
    # same answer at the same pose, and nothing once the tool has withdrawn (a released stylus
    # was pushed with the last force for as long as the pause lasted)
    np.testing.assert_allclose(held, pressed, rtol=0.25, atol=0.02)
    assert np.array_equal(exchange(executor, probe, PRESSED), held)
    away = move(executor, probe, PRESSED, ABOVE, 0.2)
    assert not away[-1].any()
    np.testing.assert_array_equal(next_cloud(executor, probe)[0], deformed)
    rest = model.rest_positions.astype(np.float32).astype(np.float64)
    assert np.abs(deformed - rest).max() > 0.003          # pressed 6 mm deep
    # reset while paused: exactly the rest state, and no force
    assert call(executor, probe, 'reset').success
    np.testing.assert_array_equal(next_cloud(executor, probe)[0], rest)
    assert not exchange(executor, probe, ABOVE).any()
    # resume: the physics goes on (gravity sags the tissue a little)
    assert call(executor, probe, 'resume').success and not simulator.paused
    spin_until(executor, lambda: False, 0.2)
    assert not np.array_equal(next_cloud(executor, probe)[0], rest)
    assert not exchange(executor, probe, ABOVE).any()
    events = [e['event'] for e in probe.events]
    assert events[-3:] == ['pause', 'reset', 'resume'], probe.events
    assert probe.events[-3]['steps'] == probe.events[-1]['steps'] > 0   # no step while paused


def test_particles_and_surfaces_have_the_model_sizes_and_organ_ids(graph):
    executor, simulator, probe, model = graph
    probe.clouds.clear()
    probe.surfaces.clear()
    # about 60 Hz and 20 Hz: 0.5 s on an idle machine (a loaded one gave 11 clouds in 0.5 s)
    spin_until(executor, lambda: len(probe.clouds) >= 15 and len(probe.surfaces) >= 5, 5.0)
    assert len(probe.clouds) >= 15 and len(probe.surfaces) >= 5
    positions, organs, held = point_cloud_arrays(probe.clouds[-1])
    assert not held.any()                                          # the tool is above
    assert probe.clouds[-1].header.frame_id == 'scene'
    assert positions.shape == (model.n_particles, 3)
    np.testing.assert_array_equal(organs, model.particle_organ)
    assert np.abs(positions - model.rest_positions).max() < 0.002   # near rest, tool above
    # the last cloud and the last surfaces can be a few steps apart, and the blocks still settle
    # under gravity by micrometres a step: a wrong corner would be millimetres off
    check_surfaces(probe.surfaces[-1], model, positions, atol=2e-5)


def check_surfaces(msg: MarkerArray, model, positions: np.ndarray, atol: float) -> None:
    """One TRIANGLE_LIST per organ, its name and colour, its triangle corners at ``positions``."""
    assert [m.ns for m in msg.markers] == ['left', 'right']
    assert [m.id for m in msg.markers] == [0, 1]
    for organ, marker in enumerate(msg.markers):
        assert marker.type == Marker.TRIANGLE_LIST and marker.header.frame_id == 'scene'
        triangles = model.surface_triangles[model.organ_slice('triangle', organ)]
        points = np.array([(p.x, p.y, p.z) for p in marker.points])
        np.testing.assert_allclose(points, positions[triangles.reshape(-1)], atol=atol)
        color = (marker.color.r, marker.color.g, marker.color.b)
        np.testing.assert_allclose(color, model.organs[organ].color)


def test_diagnostics_report_rate_hash_scene_and_contact_time_per_organ(graph):
    executor, simulator, probe, model = graph
    press(executor, probe)
    move(executor, probe, PRESSED, ABOVE, 0.3)
    probe.diagnostics.clear()
    assert spin_until(executor, lambda: len(probe.diagnostics) >= 2, 2.0)
    last = probe.diagnostics[-1]
    assert last['model_hash'] == model.hash == simulator.model_hash
    assert Path(last['scene_path']) == simulator.scene_path
    assert simulator.get_parameter('model_hash').value == model.hash
    assert simulator.get_parameter('scene_path').value == str(simulator.scene_path)
    # the rate reached depends on the machine's load (bench/latency.py measures it): reported,
    # positive, and never faster than real time
    assert float(last['physics_rate_hz']) > 0.0, last
    assert 0.0 < float(last['real_time_factor']) <= 1.05, last
    assert float(last['contact_time_s/left']) > 0.05, last      # simulated seconds
    assert float(last['contact_time_s/right']) == 0.0, last
    assert int(last['failed_steps']) == 0 and last['paused'] == 'False', last
    # left alone, the pressed block settles and falls asleep (the steps then cost nothing)
    assert last['tissue_resting'] == 'False', last
    assert spin_until(executor, lambda: probe.diagnostics[-1]['tissue_resting'] == 'True',
                      20.0), probe.diagnostics[-1]


def test_rest_topology_reaches_a_late_subscriber(graph):
    executor, simulator, probe, model = graph
    late = Node('late', context=probe.context)
    received = []
    late.create_subscription(MarkerArray, 'rest_surfaces', received.append, LATCHED_QOS)
    clouds = []
    late.create_subscription(PointCloud2, 'rest_particles', clouds.append, LATCHED_QOS)
    executor.add_node(late)
    try:
        assert spin_until(executor, lambda: received and clouds, 10.0)
        check_surfaces(received[0], model, model.rest_positions, atol=0.0)
        positions, organs, held = point_cloud_arrays(clouds[0])
        np.testing.assert_allclose(positions, model.rest_positions, atol=1e-7)
        np.testing.assert_array_equal(organs, model.particle_organ)
        assert not held.any()
    finally:
        executor.remove_node(late)
        late.destroy_node()


def test_bad_parameters_are_refused(scene, tmp_path):
    context = Context()
    rclpy.init(context=context)
    try:
        for name, value, error in (('integrator', 'rk4', InputError),
                                   ('tool_shape', 'cube', ToolConfigError),
                                   ('scene', str(tmp_path / 'missing.yaml'), InputError),
                                   ('physics_rate', 0.0,
                                    rclpy.exceptions.InvalidParameterValueException),
                                   ('tool_radius', 1.0,
                                    rclpy.exceptions.InvalidParameterValueException)):
            overrides = {'scene': str(scene), name: value}
            with pytest.raises(error):
                Simulator(context=context, parameter_overrides=[
                    Parameter(k, value=v) for k, v in overrides.items()])
        # the explicit scheme beyond its step limit (it diverged and reset, again and again)
        overrides = {'scene': str(scene), 'integrator': 'explicit', 'dt': 0.05}
        with pytest.raises(EngineConfigError, match='step limit of the explicit integrator'):
            Simulator(context=context, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()])
    finally:
        rclpy.shutdown(context=context)


def test_default_scene_is_found():
    assert default_scene() == REPO / 'config' / 'scenes' / 'default.yaml'


# --- across processes ----------------------------------------------------------------------------

def test_simulator_process_answers_poses_serves_reset_and_stops_on_sigint(scene, tmp_path):
    log = tmp_path / 'simulator.log'
    child = subprocess.Popen(
        [sys.executable, '-m', 'haptic_anatomy.simulator_node', '--ros-args',
         '--params-file', str(REPO / 'config' / 'simulator.yaml'),
         '-p', f'scene:={scene}', '-p', f'tool_radius:={TOOL_RADIUS}'],
        cwd=REPO, stdout=log.open('w'), stderr=subprocess.STDOUT)
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    probe = Probe(context)
    executor.add_node(probe)
    model = model_for_scene(scene)
    try:
        # before the first tool pose the tissue rests, exactly
        assert spin_until(executor, lambda: probe.clouds or child.poll() is not None,
                          CONNECT_TIMEOUT), log.read_text()
        rest = model.rest_positions.astype(np.float32).astype(np.float64)
        np.testing.assert_array_equal(point_cloud_arrays(probe.clouds[-1])[0], rest)
        deadline = time.monotonic() + CONNECT_TIMEOUT
        while exchange(executor, probe, ABOVE) is None:
            assert child.poll() is None and time.monotonic() < deadline, log.read_text()
        # a subscriber that joins late still gets the rest topology (transient local)
        received = []
        probe.create_subscription(MarkerArray, 'rest_surfaces', received.append, LATCHED_QOS)
        assert spin_until(executor, lambda: received, 10.0)
        check_surfaces(received[0], model, model.rest_positions, atol=0.0)

        free = move(executor, probe, ABOVE, ABOVE, 0.1)
        assert free and not free[-1].any()
        force = press(executor, probe)
        assert force[2] > 0.1 and force[2] > 3.0 * math.hypot(force[0], force[1]), force
        # reset while pressing: the tissue starts again from rest under the tool, which is
        # then inside it and pushes it out again: the force comes back up
        assert call(executor, probe, 'reset').success
        again = move(executor, probe, PRESSED, PRESSED, 0.3)[-1]
        assert again[2] > 0.05, again
        child.send_signal(signal.SIGINT)
        assert child.wait(timeout=10) == 0, log.read_text()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        executor.remove_node(probe)
        probe.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
