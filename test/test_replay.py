"""`haptic-anatomy replay` over real DDS: the recorded bytes come back with their timing (rate 2
halves the span), their QoS and topic selection; `--loop` repeats, a round lasting a second at
least; a driver subscribed to the device commands receives none of them, whatever `--topics`
says; replay refuses topics that another node publishes; bad files and arguments exit with
status 2 and a message, Ctrl-C at any moment with 130, never a traceback; `recover` from the
command line."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped, Wrench, WrenchStamped
from rcl_interfaces.msg import Log
from rclpy.experimental import EventsExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray
from support import pose_stamped, wrench_stamped

from msgs_util.session.qos_yaml import qos_profiles_yaml
from msgs_util.session.recording import SessionWriter

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000
INFINITE = (9223372036, 854775807)
QOS = {'history': 'unknown', 'depth': 0, 'reliability': 'best_effort', 'durability': 'volatile',
       'deadline': INFINITE, 'lifespan': INFINITE, 'liveliness': 'automatic',
       'liveliness_lease_duration': INFINITE, 'avoid_ros_namespace_conventions': False}
N = 100  # per topic, 100 Hz: a 0.99 s recording
#: The replayed topics of the session, and its device commands: the bridge's outputs (one under a
#: namespace) and a force command remapped to a name of its own
PLAYED = {'/measured_cp': PoseStamped, '/tool_pose': PoseStamped}
COMMANDS = {'/servo_cf': WrenchStamped, '/robot/servo_cf_wrench': Wrench,
            '/servo_cf_array': Float64MultiArray, '/device/force_command': WrenchStamped}


def cli(*args: str, **kwargs) -> subprocess.Popen:
    """The CLI as the user runs it."""
    return subprocess.Popen([sys.executable, '-m', 'haptic_anatomy.cli', *map(str, args)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kwargs)


@pytest.fixture(scope='module')
def session(tmp_path_factory) -> tuple[Path, dict[str, list[bytes]]]:
    """/measured_cp best effort, /tool_pose reliable, and the device commands of 1000 N."""
    path = tmp_path_factory.mktemp('replay') / 'session.mcap'
    sent: dict[str, list[bytes]] = {topic: [] for topic in PLAYED}
    with SessionWriter(path) as writer:
        poses = writer.add_topic('/measured_cp', 'geometry_msgs/msg/PoseStamped',
                                 qos_profiles_yaml([QOS]))
        tool = writer.add_topic('/tool_pose', 'geometry_msgs/msg/PoseStamped',
                                qos_profiles_yaml([dict(QOS, reliability='reliable')]))
        commands = {topic: writer.add_topic(topic, f'{cls.__module__.split(".")[0]}/msg/'
                                            f'{cls.__name__}',
                                            qos_profiles_yaml([dict(QOS, reliability='reliable')]))
                    for topic, cls in COMMANDS.items()}
        for k in range(N):
            stamp = T0 + k * 10_000_000
            pose = bytes(serialize_message(pose_stamped(np.array([k * 1e-3, 0, 0.0]),
                                                        np.array([0, 0, 0, 1.0]), stamp, 'd')))
            wrench = wrench_stamped(np.array([0, 0, 1000.0]), np.zeros(3), stamp, 'd')
            writer.add_message(poses, stamp + 100_000, stamp, pose)
            writer.add_message(tool, stamp + 200_000, stamp, pose)
            for topic, message in (('/servo_cf', wrench), ('/robot/servo_cf_wrench', wrench.wrench),
                                   ('/servo_cf_array', Float64MultiArray(data=[0, 0, 1000.0])),
                                   ('/device/force_command', wrench)):
                writer.add_message(commands[topic], stamp + 300_000, stamp,
                                   bytes(serialize_message(message)))
            sent['/measured_cp'].append(pose)
            sent['/tool_pose'].append(pose)
    return path, sent


@pytest.fixture(scope='module')
def listener():
    """A node receiving the replayed topics raw, with receive times, and a fake device driver that
    subscribes to the device commands (it never publishes: no check of the graph can see it)."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('replay_listener', context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    received: dict[str, list[tuple[float, bytes]]] = {t: [] for t in {**PLAYED, **COMMANDS}}
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)   # matches any
    for topic, cls in {**PLAYED, **COMMANDS}.items():
        node.create_subscription(cls, topic, lambda data, topic=topic: received[topic].append(
            (time.monotonic(), data)), qos, raw=True)

    def listen(proc: subprocess.Popen, until=None) -> tuple[dict, dict]:
        """Spin while ``proc`` runs (or until ``until()``); returns (received, publisher QoS)."""
        for messages in received.values():
            messages.clear()
        offered = {}
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            for topic in received:
                infos = node.get_publishers_info_by_topic(topic) if topic not in offered else ()
                if infos:
                    offered[topic] = infos[0].qos_profile.reliability
            if until is not None and until(received):
                break
        return {t: list(m) for t, m in received.items()}, offered

    yield listen
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def span(messages: list[tuple[float, bytes]]) -> float:
    return messages[-1][0] - messages[0][0]


def test_replay_publishes_the_recorded_bytes_with_their_timing_and_qos(session, listener):
    path, sent = session
    proc = cli('replay', path)
    received, offered = listener(proc)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert f'replayed {2 * N} messages on 2 topics' in out
    assert [data for _, data in received['/measured_cp']] == sent['/measured_cp']
    assert [data for _, data in received['/tool_pose']] == sent['/tool_pose']
    assert 0.85 < span(received['/measured_cp']) < 1.3  # recorded: 0.99 s
    assert offered == {'/measured_cp': ReliabilityPolicy.BEST_EFFORT,
                       '/tool_pose': ReliabilityPolicy.RELIABLE}
    assert all(received[topic] == [] for topic in COMMANDS)


def test_rate_two_halves_the_span_and_topics_select(session, listener):
    path, sent = session
    proc = cli('replay', path, '--rate', 2, '--topics', '/measured_cp')
    received, _ = listener(proc)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert [data for _, data in received['/measured_cp']] == sent['/measured_cp']
    assert received['/tool_pose'] == []
    assert 0.40 < span(received['/measured_cp']) < 0.7  # 0.99 s / 2


@pytest.mark.parametrize('topics', [(), tuple(COMMANDS), ('/servo_cf', '/tool_pose')])
def test_a_driver_subscribed_to_the_device_commands_receives_none(session, listener, topics):
    """A driver only subscribes: replay publishes no recorded device command (here 1000 N), not
    the bridge's outputs in any namespace, nor a force command type under another name, whatever
    --topics says; it says on stderr how many it held back, and why."""
    path, sent = session
    proc = cli('replay', path, '--delay', '0', *(('--topics', *topics) if topics else ()))
    received, _ = listener(proc)
    out, err = proc.communicate(timeout=10)
    assert {topic: len(received[topic]) for topic in COMMANDS} == dict.fromkeys(COMMANDS, 0)
    held = sorted(set(topics or COMMANDS) & set(COMMANDS))
    if set(topics) <= set(COMMANDS) and topics:     # nothing else selected: nothing to do
        assert proc.returncode == 2 and err.count('\n') == 1, err
        assert err.startswith('haptic-anatomy replay: error: ') and 'nothing to replay' in err
    else:
        assert proc.returncode == 0, err
        assert f'replay: not replaying {len(held)} topics ({", ".join(held)}): recorded device ' \
            'commands are never replayed' in err, err
        for topic in set(topics or PLAYED) & set(PLAYED):
            assert [data for _, data in received[topic]] == sent[topic]
    assert 'Traceback' not in err


def test_help_says_that_device_commands_are_never_replayed():
    out, _ = cli('replay', '--help').communicate(timeout=30)
    assert 'Recorded device commands are never replayed, whatever --topics says' in \
        ' '.join(out.split())


def test_loop_plays_again_until_interrupted(session, listener):
    path, sent = session
    proc = cli('replay', path, '--rate', 4, '--loop', '--topics', '/measured_cp')
    try:
        received, _ = listener(proc, until=lambda got: len(got['/measured_cp']) >= 2.5 * N)
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 130 and 'Traceback' not in err, err  # ended by Ctrl-C
    # best effort, as recorded: a busy machine may drop a message, never reorder or invent one
    index = {data: k for k, data in enumerate(sent['/measured_cp'])}
    order = [index[data] for _, data in received['/measured_cp']]
    restarts = [k + 1 for k, (a, b) in enumerate(zip(order, order[1:])) if b <= a]
    assert len(restarts) >= 2                       # played from the start again, twice
    for run in np.split(np.array(order), restarts)[1:-1]:
        assert run[0] <= 2 and run[-1] >= N - 3 and len(run) >= 0.95 * N     # a whole round


def test_replay_refuses_topics_that_another_node_publishes(session, listener):
    """A running workstation publishes the topics: replay would feed it recorded poses. It refuses
    before publishing anything, and plays once the other publisher is gone."""
    path, sent = session
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('live_bridge', context=context)
    try:
        live = node.create_publisher(PoseStamped, '/tool_pose', 10)
        proc = cli('replay', path, '--topics', *PLAYED)
        received, _ = listener(proc)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 2, err
        assert err.startswith('haptic-anatomy replay: error: another node already publishes '
                              '/tool_pose on ROS domain ') and err.count('\n') == 1, err
        assert err.rstrip().endswith('stop the workstation, set another ROS_DOMAIN_ID, or leave '
                                     'these topics out with --topics'), err
        assert all(m == [] for m in received.values())     # nothing of the file
        node.destroy_publisher(live)
        proc = cli('replay', path, '--topics', '/tool_pose')
        received, _ = listener(proc)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert [data for _, data in received['/tool_pose']] == sent['/tool_pose']
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_topics_replay_publishes_on_its_own_node_are_not_taken_for_another_node(tmp_path):
    """Replay's own node publishes /rosout and /parameter_events: a file that holds them (ros2
    bag record -a) plays on a free domain."""
    path = tmp_path / 'rosout.mcap'
    with SessionWriter(path) as writer:
        channel = writer.add_topic('/rosout', 'rcl_interfaces/msg/Log', qos_profiles_yaml([QOS]))
        writer.add_message(channel, T0, T0, bytes(serialize_message(Log(msg='hello'))))
    free = dict(os.environ, ROS_DOMAIN_ID=str(150 + os.getpid() % 50))     # no other node there
    proc = cli('replay', path, '--topics', '/rosout', '--delay', '0', env=free)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert 'replayed 1 messages on 1 topics' in out, out


def test_loop_rounds_last_a_second_at_least(tmp_path, listener):
    """A selection whose messages all have one time (here one message) is sent once a round, and
    a round lasts MIN_ROUND_S = 1 s at least: not as fast as the CPU allows."""
    path = tmp_path / 'one_time.mcap'
    pose = bytes(serialize_message(pose_stamped(np.zeros(3), np.array([0, 0, 0, 1.0]), T0, 'd')))
    with SessionWriter(path) as writer:
        poses = writer.add_topic('/measured_cp', 'geometry_msgs/msg/PoseStamped',
                                 qos_profiles_yaml([QOS]))
        wrenches = writer.add_topic('/servo_cf', 'geometry_msgs/msg/WrenchStamped',
                                    qos_profiles_yaml([QOS]))
        writer.add_message(poses, T0, T0, pose)
        for k in range(N):
            writer.add_message(wrenches, T0 + k * 10_000_000, T0, bytes(serialize_message(
                wrench_stamped(np.zeros(3), np.zeros(3), T0, 'd'))))
    proc = cli('replay', path, '--loop', '--topics', '/measured_cp')
    try:
        received, _ = listener(proc, until=lambda got: got['/measured_cp'] and (
            time.monotonic() - got['/measured_cp'][0][0] > 3.5))
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 130 and 'Traceback' not in err, err
    times = np.array([t for t, _ in received['/measured_cp']])
    assert {data for _, data in received['/measured_cp']} == {pose}
    assert 3 <= len(times) <= 5, len(times)     # rounds at 0, 1, 2, 3 s (best effort: one lost)
    assert np.diff(times).min() > 0.9


def _mapped(pid: int, library: str) -> bool:
    """Whether process ``pid`` has a shared library of this name loaded."""
    try:
        return library in Path(f'/proc/{pid}/maps').read_text()
    except OSError:     # it has ended
        return False


@pytest.mark.parametrize('after', [0.0, 0.1, 0.3, 1.0])
def test_ctrl_c_at_any_moment_ends_quietly(session, after):
    """Ctrl-C ``after`` s once rclpy's libraries load (the subcommand module's import, which
    takes about 0.5 s), then during its arguments, file reading and discovery: status 130, no
    traceback (Ctrl-C during playback: test_loop_plays_again_until_interrupted)."""
    proc = cli('replay', session[0], '--loop')
    deadline = time.monotonic() + 30
    while not _mapped(proc.pid, 'librcl.so') and proc.poll() is None:
        assert time.monotonic() < deadline, 'rclpy never loaded'
        time.sleep(0.001)
    time.sleep(after)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and 'Traceback' not in err and 'KeyboardInterrupt' not in err, \
        (proc.returncode, err)


def _with_deadline(tmp_path: Path, deadline: tuple[int, int]) -> Path:
    """A session whose /measured_cp publishers offered this deadline (sec, nsec)."""
    path = tmp_path / 'deadline.mcap'
    with SessionWriter(path) as writer:
        poses = writer.add_topic('/measured_cp', 'geometry_msgs/msg/PoseStamped',
                                 qos_profiles_yaml([dict(QOS, deadline=deadline)]))
        writer.add_message(poses, T0, T0, bytes(serialize_message(PoseStamped())))
    return path


def _cut(path: Path, tmp_path: Path) -> Path:
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
    return cut


def _crafted(tmp_path: Path, type_name: str = 'this/msg/Zen', topic: str = '/zen') -> Path:
    """A session of one crafted topic (this/msg/Zen: importing it prints a poem)."""
    path = tmp_path / 'crafted.mcap'
    with SessionWriter(path) as writer:
        schema = writer.add_schema(type_name, 'ros2msg', b'string data')
        channel = writer.add_channel(topic, schema, {'offered_qos_profiles': qos_profiles_yaml(
            [QOS]), 'topic_type_hash': ''})
        writer.add_message(channel, T0, T0, b'\x00\x01\x00\x00\x01\x00\x00\x00\x00')
    return path


@pytest.mark.parametrize('make, args, problem', [
    (_cut, (), 'truncated'),
    (lambda p, t: (t / 'scene.mcap').write_text('organs: []\n') and t / 'scene.mcap', (),
     'not an MCAP file'),
    (lambda p, t: t / 'missing.mcap', (), 'no such file'),
    (lambda p, t: p, ('--topics', '/joy'), 'no topic /joy'),
    (lambda p, t: p, ('--rate', '0'), '--rate must be from 0.001 to 1e+06, not 0.0'),
    (lambda p, t: p, ('--rate=1e-300',), '--rate must be from 0.001 to 1e+06, not 1e-300'),
    (lambda p, t: p, ('--rate', 'inf'), '--rate must be from 0.001 to 1e+06, not inf'),
    (lambda p, t: _with_deadline(t, (99999999999999, 0)),
     (), "topic /measured_cp: recorded QoS deadline {'sec': 99999999999999, 'nsec': 0} is longer "
         'than a duration holds'),
    (lambda p, t: _crafted(t), ('--topics', '/zen'), 'message type this/msg/Zen is not installed'),
    (lambda p, t: _crafted(t, 'std_srvs/srv/Trigger'), ('--topics', '/zen'),
     'message type std_srvs/srv/Trigger is not installed'),
    (lambda p, t: _crafted(t, 'std_msgs/msg/String', '/bad topic!'), ('--topics', '/bad topic!'),
     "'/bad topic!': not a topic name"),
    (lambda p, t: _crafted(t, 'std_msgs/msg/String', ''), ('--topics', ''),
     "'': not a topic name"),
    (lambda p, t: _with_deadline(t, (-1, 0)),
     (), "topic /measured_cp: recorded QoS deadline {'sec': -1, 'nsec': 0} is negative"),
])
def test_bad_input_exits_with_status_2_and_a_message(session, tmp_path, make, args, problem):
    path = make(session[0], tmp_path)
    proc = cli('replay', path, *args)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and err.startswith('haptic-anatomy replay: error: ') and \
        problem in err and err.count('\n') == 1, err
    assert 'Beautiful is better than ugly' not in out + err


def test_recover_from_the_command_line(session, tmp_path):
    cut = _cut(session[0], tmp_path)
    proc = cli('recover', cut, '-o', tmp_path / 'whole.mcap')
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert 'cut off' in out and f'written to {tmp_path / "whole.mcap"}' in out
    proc = cli('recover', tmp_path / 'whole.mcap', '-o', tmp_path / 'whole.mcap')
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and 'must not replace the source' in err
