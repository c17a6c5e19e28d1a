"""The session_recorder node over real DDS: what a test node publishes is in the file, read back by
rosbags, mcap-ros2 and rclpy; a recorder that joins late gets a transient-local backlog; SIGKILL
loses at most the last chunk and `recover` completes the file; a file-size limit stops it with an
error and a valid file, from its first bytes on; SIGTERM closes it."""
from __future__ import annotations

import json
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import numpy as np
import pytest
import rclpy
import rclpy.executors
from geometry_msgs.msg import PoseStamped, WrenchStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from support import pose_stamped, wrench_stamped

from msgs_util.convert import point_cloud
from msgs_util.nodes import RECORD_QOS
from msgs_util.session import reading, recover as recover_mod, scan
from msgs_util.session.layout import (LOSSES_METADATA, MODEL_ATTACHMENT, PARAMETERS_METADATA,
                                      SESSION_FORMAT, SESSION_METADATA, WORKSTATION_TOPICS)
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.building.model import from_bytes
from soft_tissue_sim.resources import share_directories

REPO = Path(__file__).resolve().parents[1]
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


def _own_context_node(name: str):
    """A node in a context of its own, shut down when the fixture ends."""
    context = rclpy.Context()
    rclpy.init(context=context)
    test_node = rclpy.create_node(name, context=context)
    yield test_node
    test_node.destroy_node()
    rclpy.try_shutdown(context=context)


@pytest.fixture(scope='module')
def node():
    yield from _own_context_node('recorder_test_publisher')


def _fastdds_segments(pid: int) -> set[str]:
    """The Fast DDS shared-memory segments a process maps (its own, not the shared port files)."""
    with open(f'/proc/{pid}/maps') as maps:
        return set(re.findall(r'/dev/shm/(fastrtps_[0-9a-f]{16})\n', maps.read()))


@pytest.fixture
def private_node():
    """A participant of its own: one that talked to a SIGKILLed process keeps the dead shared-memory
    port mapped, and a new process reusing that port would never hear from it (Fast DDS)."""
    yield from _own_context_node('recorder_test_killer')


@contextmanager
def recorder(output: Path, *params: str, preexec_fn=None, ros_args: Sequence[str] = ()):
    """The session_recorder process writing ``output``; SIGINT (then SIGKILL) at the end.
    ``params``: 'name:=value' each; ``ros_args``: more ROS arguments (e.g. a params file)."""
    args = [sys.executable, '-m', 'haptic_anatomy.recorder_node', '--ros-args',
            '-p', f'output:={output}', '-p', 'discovery_period:=0.1', *ros_args]
    for param in params:
        args += ['-p', param]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, preexec_fn=preexec_fn)
    try:
        deadline = time.monotonic() + 15
        while not output.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def wait_matched(publishers, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.get_subscription_count() for p in publishers):
        assert time.monotonic() < deadline, 'the recorder did not subscribe'
        time.sleep(0.02)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT) -> str:
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=15)
    return out


@pytest.fixture(scope='module')
def default_model():
    """The default scene's model, in the model cache the recorders of these tests load it from."""
    return model_for_scene(REPO / 'config/scenes/default.yaml')


def test_records_what_is_published_as_rosbag2_would(node, tmp_path, default_model):
    output = tmp_path / 'session.mcap'
    if not node.has_parameter('gain'):
        node.declare_parameter('gain', 2.5)
    # the node answers the recorder's parameter requests meanwhile
    executor = rclpy.executors.SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        with recorder(output, 'scene_path:=config/scenes/default.yaml',
                      'chunk_period:=0.3', 'session_id:=s-42',
                      'parameter_nodes:=[recorder_test_publisher, absent_node]') as proc:
            # published after the recorder started: picked up when they appear
            poses = node.create_publisher(PoseStamped, 'measured_cp', RELIABLE)
            # offered reliable, as the bridge does for drivers; recorded best effort
            wrenches = node.create_publisher(WrenchStamped, 'servo_cf', RELIABLE)
            clouds = node.create_publisher(PointCloud2, 'particles', RELIABLE)
            wait_matched([poses, wrenches, clouds])
            taken = {t: {i.qos_profile.reliability for i in node.get_subscriptions_info_by_topic(t)}
                     for t in ('/measured_cp', '/servo_cf')}
            sent_at = []
            rng = np.random.default_rng(1)
            start = time.monotonic()
            for k in range(300):
                before = time.time_ns()
                poses.publish(pose_stamped(np.array([k * 1e-3, 0.0, 0.0]),
                                           np.array([0, 0, 0, 1.0]), before, 'device'))
                sent_at.append((before, time.time_ns()))
                wrenches.publish(wrench_stamped(np.array([0.0, 0.0, k]), np.zeros(3), before,
                                                'device'))
                if k % 8 == 0:  # about 60 Hz
                    clouds.publish(point_cloud(rng.normal(size=(5000, 3)), np.zeros(5000, int),
                                               before, 'scene'))
                time.sleep(max(0.0, start + (k + 1) * 0.002 - time.monotonic()))
            published_clouds = len(range(0, 300, 8))
            span = time.monotonic() - start
            time.sleep(0.3)
            log = stop(proc)
    finally:
        executor.shutdown()
        spinner.join()
        executor.remove_node(node)
    assert proc.returncode == 0 and 'Traceback' not in log, log
    for publisher in (poses, wrenches, clouds):
        node.destroy_publisher(publisher)

    with AnyReader([output]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        by_topic = {}
        for connection, log_time, raw in reader.messages():
            by_topic.setdefault(connection.topic, []).append(
                (log_time, reader.deserialize(raw, connection.msgtype)))
    assert counts['/measured_cp'] == 300  # reliable: every one
    assert [m.pose.position.x for _, m in by_topic['/measured_cp']] == pytest.approx(
        [k * 1e-3 for k in range(300)])
    assert 285 <= counts['/servo_cf'] <= 300  # best effort over loopback
    assert abs(counts['/particles'] - 10.0 * span) <= 1.5  # kept at 10 Hz of about 60 Hz
    assert published_clouds > 4 * counts['/particles']

    jazzy = get_typestore(Stores.ROS2_JAZZY)
    with open(output, 'rb') as f:
        mcap = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = {c.topic: c for c in mcap.get_summary().channels.values()}
        publish_times = []
        for schema, channel, message, decoded in mcap.iter_decoded_messages():
            cls = {'/measured_cp': PoseStamped, '/servo_cf': WrenchStamped,
                   '/particles': PointCloud2}[channel.topic]
            assert deserialize_message(message.data, cls).header.frame_id == decoded.header.frame_id
            assert message.log_time >= message.publish_time  # received after it was sent
            if channel.topic == '/measured_cp':
                publish_times.append((message.publish_time, message.sequence))
    # publish time = the source timestamp: inside the publish() call of each message
    assert all(a <= t <= b for (t, _), (a, b) in zip(publish_times, sent_at))
    assert [s for _, s in publish_times] == list(range(1, 301))
    for topic, type_name in (('/measured_cp', 'geometry_msgs/msg/PoseStamped'),
                             ('/servo_cf', 'geometry_msgs/msg/WrenchStamped'),
                             ('/particles', 'sensor_msgs/msg/PointCloud2')):
        package, _, name = type_name.split('/')
        installed = json.loads((share_directories()[-1] / package / 'msg'
                                / f'{name}.json').read_text())['type_hashes'][0]['hash_string']
        assert channels[topic].metadata['topic_type_hash'] == installed \
            == jazzy.hash_rihs01(type_name)
    assert 'reliability: reliable' in channels['/measured_cp'].metadata['offered_qos_profiles']
    assert 'reliability: reliable' in channels['/servo_cf'].metadata['offered_qos_profiles']
    assert taken == {'/measured_cp': {ReliabilityPolicy.RELIABLE},
                     '/servo_cf': {ReliabilityPolicy.BEST_EFFORT}}

    summary = reading.read_summary(output)
    session = summary.metadata[SESSION_METADATA]
    assert session['session_id'] == 's-42' and session['model_hash'] == default_model.hash
    assert session['session_format'] == SESSION_FORMAT
    # the parameters of the nodes named: of those that were there
    recorded = summary.metadata[PARAMETERS_METADATA + '/recorder_test_publisher']
    assert json.loads(recorded['gain']) == 2.5 and json.loads(recorded['use_sim_time']) is False
    assert PARAMETERS_METADATA + '/absent_node' not in summary.metadata
    assert session['scene_attachment'] == 'default.yaml' and session['software_version']
    parameters = json.loads(session['parameters'])
    assert parameters['chunk_period'] == 0.3 and parameters['rate_limits'] == ['particles=10.0']
    scene = reading.read_attachment(summary, summary.attachment_indexes[0])
    assert scene.data == (REPO / 'config/scenes/default.yaml').read_bytes()
    # the model the simulator ran travels with the session, whatever rebuilds it later
    assert session['model_attachment'] == MODEL_ATTACHMENT
    attached = from_bytes(reading.attachment_named(summary, MODEL_ATTACHMENT), 'attached')
    assert attached.hash == default_model.hash
    assert np.array_equal(attached.rest_positions, default_model.rest_positions)
    assert summary.statistics.chunk_count >= 2  # closed by age (0.3 s) during ~0.7 s


def test_file_size_limit_stops_the_recording_with_an_error_and_a_valid_file(node, tmp_path):
    output = tmp_path / 'full.mcap'
    limit = 600_000

    def limit_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    with recorder(output, 'rate_limits:=[particles=1000.0]', 'chunk_max_bytes:=200000',
                  preexec_fn=limit_size) as proc:
        clouds = node.create_publisher(PointCloud2, 'particles', RELIABLE)
        wait_matched([clouds])
        rng = np.random.default_rng(2)
        deadline = time.monotonic() + 10
        while proc.poll() is None and time.monotonic() < deadline:
            clouds.publish(point_cloud(rng.normal(size=(5000, 3)), np.zeros(5000, int),
                                       time.time_ns(), 'scene'))
            time.sleep(1 / 30)
        log, _ = proc.communicate(timeout=10)
    node.destroy_publisher(clouds)
    assert proc.returncode == 1, log  # ended by itself
    assert re.search(r'recording to .*full\.mcap stopped: the file-size limit is reached', log)
    assert 'Traceback' not in log
    assert output.stat().st_size <= limit
    with AnyReader([output]) as reader:
        kept = sum(1 for _ in reader.messages())
    assert kept >= 2 and f'valid with {kept} messages' in log


@pytest.mark.parametrize('limit', [300, 1200])
def test_file_size_limit_at_the_start_stops_with_a_one_line_error(tmp_path, limit):
    # 300 bytes: not even the first records of the file; 1200: not the session metadata
    output = tmp_path / 'full.mcap'

    def limit_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    done = subprocess.run([sys.executable, '-m', 'haptic_anatomy.recorder_node', '--ros-args',
                           '-p', f'output:={output}', '-p', 'topics:=[particles]'], cwd=REPO,
                          capture_output=True, text=True, timeout=30, preexec_fn=limit_size)
    log = done.stdout + done.stderr
    assert done.returncode == 1 and 'Traceback' not in log, log  # as a write failing later
    errors = [line for line in log.splitlines() if 'ERROR' in line]
    assert len(errors) == 1 and re.search(
        r'recording to .*full\.mcap stopped: the file-size limit is reached', errors[0])
    assert output.stat().st_size <= limit
    assert reading.read_summary(output).statistics.message_count == 0  # closed: a valid file


def test_a_late_recorder_gets_the_whole_backlog_of_a_transient_local_topic(node, tmp_path):
    # RECORD_QOS promises it: 1000 messages (a second at 1 kHz) kept for a late joiner
    steps = node.create_publisher(WrenchStamped, 'physics_step', RECORD_QOS)
    for k in range(RECORD_QOS.depth):
        steps.publish(wrench_stamped(np.array([0.0, 0.0, float(k)]), np.zeros(3), k, 'device'))
    output = tmp_path / 'late.mcap'
    try:
        with recorder(output, 'topics:=[physics_step, particles]',
                      'parameter_nodes:=[none]') as proc:
            wait_matched([steps])
            time.sleep(1.0)
            log = stop(proc)
    finally:
        node.destroy_publisher(steps)
    assert proc.returncode == 0, log
    with AnyReader([output]) as reader:
        forces = [reader.deserialize(raw, c.msgtype).wrench.force.z
                  for c, _, raw in reader.messages()]
    assert forces == [float(k) for k in range(RECORD_QOS.depth)]


@pytest.mark.parametrize('params, topics, rate_limits', [
    (['topics:=[measured_cp]'], ['measured_cp'], ['particles=10.0']),
    (['topics:=[measured_cp]', 'rate_limits:=[]'], ['measured_cp'], []),
    (['topics:=[]'], [], ['particles=10.0']),
    ([], list(WORKSTATION_TOPICS), []),  # rate_limits: [] in a params file
])
def test_empty_lists_and_limits_of_unrecorded_topics_are_accepted(tmp_path, params, topics,
                                                                  rate_limits):
    output, params_file = tmp_path / 'subset.mcap', tmp_path / 'recorder.yaml'
    params_file.write_text('/**:\n  ros__parameters:\n    rate_limits: []\n')
    with recorder(output, *params,
                  ros_args=[] if params else ['--params-file', str(params_file)]) as proc:
        time.sleep(0.5)
        log = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0 and 'Traceback' not in log, log
    ignored = 'rate_limits of topics that are not recorded are ignored: /particles' in log
    assert ignored == (bool(rate_limits) and 'particles' not in topics)
    parameters = json.loads(reading.read_summary(output).metadata[SESSION_METADATA]['parameters'])
    assert parameters['topics'] == topics and parameters['rate_limits'] == rate_limits


def test_sigterm_closes_the_file(tmp_path):
    output = tmp_path / 'quiet.mcap'
    with recorder(output) as proc:
        time.sleep(0.5)
        log = stop(proc, signal.SIGTERM)
    assert proc.returncode == 0, log
    summary = reading.read_summary(output)
    assert summary.statistics.message_count == 0 and SESSION_METADATA in summary.metadata
    with AnyReader([output]) as reader:
        assert reader.message_count == 0


@pytest.mark.parametrize('params, problem', [
    (['rate_limits:=[particles]'], "rate_limits entry 'particles' is not 'topic=rate'"),
    (['scene_path:=/nonexistent/scene.yaml'], 'scene_path: cannot read /nonexistent/scene.yaml'),
    (['compression:=brotli'], 'compression must be one of zstd, lz4, none'),
    (['scene_path:=config/scenes/default.yaml', 'model_hash:=sha-xyz'],
     'gives model '),
])
def test_bad_parameters_are_refused_before_recording(tmp_path, params, problem, default_model):
    output = tmp_path / 'never.mcap'
    done = subprocess.run([sys.executable, '-m', 'haptic_anatomy.recorder_node', '--ros-args',
                           '-p', f'output:={output}',
                           *[a for p in params for a in ('-p', p)]], cwd=REPO,
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and problem in done.stderr, done.stderr
    assert 'Traceback' not in done.stderr and not output.exists()


def test_sigkill_loses_at_most_the_last_chunk_and_recover_completes_the_file(private_node,
                                                                             tmp_path):
    output = tmp_path / 'killed.mcap'
    rate, chunk_period = 500.0, 0.25
    with recorder(output, f'chunk_period:={chunk_period}') as proc:
        poses = private_node.create_publisher(PoseStamped, 'measured_cp', RELIABLE)
        wait_matched([poses])
        start = time.monotonic()
        k = 0
        while time.monotonic() - start < 2.0:
            poses.publish(pose_stamped(np.array([k * 1e-3, 0.0, 0.0]), np.array([0, 0, 0, 1.0]),
                                       time.time_ns(), 'device'))
            k += 1
            time.sleep(max(0.0, start + k / rate - time.monotonic()))
        segments = _fastdds_segments(proc.pid)
        proc.kill()
        proc.wait()
    for segment in segments:  # what Fast DDS would have removed at a clean exit
        for name in (segment, f'{segment}_el'):
            Path('/dev/shm', name).unlink(missing_ok=True)

    with pytest.raises(reading.RecordingFileError, match='truncated'):
        reading.read_summary(output)
    ends = [item for item in scan.scan(output) if isinstance(item, scan.ScanEnd)]
    unreadable = [item for item in scan.scan(output) if isinstance(item, scan.Unreadable)]
    assert not unreadable and len(ends) == 1
    report = recover_mod.recover(output)
    assert report.lost_chunks == 0
    with AnyReader([report.output]) as reader:
        xs = [reader.deserialize(raw, c.msgtype).pose.position.x for c, _, raw in reader.messages()]
    # an unbroken prefix of what was published: all but the last chunk (0.25 s) and what was in
    # flight, with a margin for the stalls of this shared machine
    assert xs == pytest.approx([i * 1e-3 for i in range(len(xs))])
    assert k - rate * (chunk_period + 0.75) <= len(xs) <= k


def _publish_at(rate: float, publishers, done: threading.Event) -> list[int]:
    """Publish UInt32 1, 2, 3, ... on each of ``publishers`` at ``rate`` Hz from a thread until
    ``done`` is set; the list (its one element: the last number sent) is filled as it goes."""
    sent = [0]

    def run():
        start = time.monotonic()
        while not done.is_set():
            sent[0] += 1
            for publisher in publishers:
                publisher.publish(UInt32(data=sent[0]))
            time.sleep(max(0.0, start + sent[0] / rate - time.monotonic()))

    threading.Thread(target=run, daemon=True).start()
    return sent


def test_a_stalled_recorder_records_exactly_what_it_lost(private_node, tmp_path):
    # a 1 kHz stream offered reliable with two seconds of history (nothing need be lost), and one
    # best effort with a history of one (what a stall costs is lost before the recorder sees it)
    output = tmp_path / 'stalled.mcap'
    topics = {'/stall_reliable': QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE),
              '/stall_best_effort': BEST_EFFORT}
    publishers = [private_node.create_publisher(UInt32, t, qos) for t, qos in topics.items()]
    done = threading.Event()
    try:
        with recorder(output, f'topics:=[{", ".join(topics)}]', 'parameter_nodes:=[none]',
                      'fsync:=false') as proc:
            wait_matched(publishers)
            sent = _publish_at(1000.0, publishers, done)
            time.sleep(1.0)
            proc.send_signal(signal.SIGSTOP)
            try:
                time.sleep(1.0)
            finally:
                proc.send_signal(signal.SIGCONT)
            time.sleep(1.5)
            done.set()
            time.sleep(1.0)                     # what is in flight arrives
            log = stop(proc)
    finally:
        done.set()
        for publisher in publishers:
            private_node.destroy_publisher(publisher)
    assert proc.returncode == 0 and 'Traceback' not in log, log
    with open(output, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        received = {topic: [] for topic in topics}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            received[channel.topic].append(decoded.data)
        f.seek(0)
        records = [m.metadata for m in make_reader(f).iter_metadata()
                   if m.name == LOSSES_METADATA]
    stored = {topic: json.loads(text) for topic, text in records[-1].items()}
    for topic, numbers in received.items():
        assert numbers == sorted(set(numbers)) and len(numbers) > 1000, (topic, numbers[:5], log)
        missing = set(range(numbers[0], numbers[-1] + 1)) - set(numbers)
        # nothing is missing, or exactly what is missing is recorded as lost
        assert stored[topic]['lost'] == len(missing), (topic, sorted(missing)[:3], stored[topic])
        assert [(p['first'], p['last'], p['received']) for p in stored[topic]['publishers']] \
            == [(numbers[0], numbers[-1], len(numbers))]
        print(f'{topic}: {sent[0]} sent, {len(numbers)} recorded, {len(missing)} missing, '
              f'{stored[topic]["lost"]} recorded as lost')
        if missing:
            assert re.search(rf'lost by the recorder .*{topic} {len(missing)} in', log), log
