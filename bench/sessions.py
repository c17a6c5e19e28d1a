"""Session benchmark: the recorder under the workstation's load, grading, re-simulation.

1. Recording: a load process publishes device poses (measured_cp, PoseStamped, best effort) and
   wrenches (servo_cf, WrenchStamped, reliable as the bridge offers them) at 1 kHz, and a
   5000-point particle cloud (particles, PointCloud2) at 60 Hz; session_recorder records them
   with its default parameters (particles kept at 10 Hz, zstd chunks of 1 s):
   recorder_cpu_percent (of one core, user + system, all its threads including Fast DDS's, over
   the measured window), mb_per_minute (file size over recorded duration), recorded_hz per topic
   (did it keep up).
2. Grading: a synthetic 10-minute session (five 1 kHz streams, 10 Hz particle frames of 5306
   points, as the recorder lays them out) graded with the default rubric: grade_s_per_10min
   (reading and metrics, :func:`haptic_anatomy.grading.grade.grade_session`), report_s (JSON +
   HTML).
3. Re-simulation of bags/sample_session.mcap: resim_realtime_factor (seconds of session per
   second), resim_steps_per_s, resim_exact.

Noisy: 2 cores shared with whatever else runs.

Run: .venv/bin/python bench/sessions.py [SECONDS]   (default 20 s measured after a 3 s warm-up)
"""
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.serialization import serialize_message
from sensor_msgs.msg import PointCloud2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from haptic_anatomy.grading import grade  # noqa: E402
from haptic_anatomy.grading.output import write_reports  # noqa: E402
from haptic_anatomy.resimulate import resimulate  # noqa: E402
from msgs_util.convert import MarkerArrayEncoder, StampedCodec, point_cloud, time_msg  # noqa: E402
from msgs_util.nodes import COMMAND_QOS, STREAM_QOS  # noqa: E402
from msgs_util.session.layout import SESSION_FORMAT, SESSION_METADATA  # noqa: E402
from msgs_util.session.qos_yaml import INFINITE_DURATION, qos_profiles_yaml  # noqa: E402
from msgs_util.session.reading import read_summary  # noqa: E402
from msgs_util.session.recording import SessionWriter  # noqa: E402
from soft_tissue_sim.building.creation import box_tetmesh  # noqa: E402
from soft_tissue_sim.building.tetmesh import boundary_triangles  # noqa: E402

SAMPLE = REPO / 'bags' / 'sample_session.mcap'


def publish_load(seconds: float) -> None:
    """The load: 1 kHz pose and wrench, 60 Hz 5000-point cloud, for ``seconds``."""
    rclpy.init()
    node = rclpy.create_node('session_bench_load')
    poses = node.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
    wrenches = node.create_publisher(WrenchStamped, 'servo_cf', COMMAND_QOS)   # as the bridge
    clouds = node.create_publisher(PointCloud2, 'particles', STREAM_QOS)
    rng = np.random.default_rng(0)
    particles = rng.normal(scale=0.05, size=(5000, 3))
    organs = np.arange(5000) % 4
    pose, push = PoseStamped(), WrenchStamped()
    pose.header.frame_id = push.header.frame_id = 'device'
    pose.pose.position.z, pose.pose.orientation.w = 0.1, 1.0
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        now = time.time_ns()
        t = k * 1e-3
        pose.header.stamp = push.header.stamp = time_msg(now)
        pose.pose.position.x = float(0.01 * np.sin(t))
        push.wrench.force.z = float(-np.sin(t))
        poses.publish(pose)
        wrenches.publish(push)
        if k % 17 == 0:  # 58.8 Hz
            particles += rng.normal(scale=1e-4, size=particles.shape)
            clouds.publish(point_cloud(particles, organs, now, 'scene'))
        k += 1
        time.sleep(max(0.0, start + k * 1e-3 - time.monotonic()))
    node.destroy_node()
    rclpy.try_shutdown()


T0 = 1_700_000_000_000_000_000
INF = INFINITE_DURATION
QOS = qos_profiles_yaml([{'history': 'keep_last', 'depth': 1, 'reliability': 'reliable',
                          'durability': 'volatile', 'deadline': INF, 'lifespan': INF,
                          'liveliness': 'automatic', 'liveliness_lease_duration': INF,
                          'avoid_ros_namespace_conventions': False}])


def write_synthetic_session(path: Path, minutes: float = 10.0, edge: float = 0.0062) -> int:
    """A synthetic session of ``minutes``: 1 kHz measured_cp, servo_cf, tool_pose,
    feedback_wrench, physics_step (:class:`~msgs_util.convert.StampedCodec`); 10 Hz particles
    (three organ boxes of tets of ``edge`` m, with noise, so that they compress like real data);
    rest particles and surfaces; session metadata; 1 s chunks. Returns its number of particles."""
    n = int(minutes * 60 * 1000)
    rng = np.random.default_rng(0)
    t = np.arange(n) * 1e-3
    stamps = T0 + np.arange(n, dtype=np.int64) * 1_000_000
    parts, triangles, offsets, start = [], [], [0], 0
    for extents, centre in (((0.12, 0.08, 0.08), (0.04, 0.04, 0.04)),
                            ((0.04, 0.03, 0.03), (0.04, 0.04, 0.11)),
                            ((0.05, 0.05, 0.08), (0.16, 0.04, 0.04))):
        p, tets = box_tetmesh(np.array(extents), edge, np.array(centre))
        parts.append(p)
        triangles.append(boundary_triangles(tets) + start)
        start += len(p)
        offsets.append(offsets[-1] + len(triangles[-1]))
    rest = np.concatenate(parts)
    organ = np.concatenate([np.full(len(p), o) for o, p in enumerate(parts)])
    surfaces = MarkerArrayEncoder(np.concatenate(triangles), np.array(offsets),
                                  np.array([[0.55, 0.2, 0.15], [0.35, 0.55, 0.2],
                                            [0.6, 0.25, 0.3]]),
                                  ['liver', 'gallbladder', 'kidney'], 'scene')
    position = np.stack([0.04 + 0.03 * np.sin(0.5 * t), 0.1 - 0.01 * np.abs(np.sin(0.3 * t)),
                         0.04 + 0.02 * np.cos(0.7 * t)], axis=1)
    force = np.zeros((n, 6))
    touching = np.sin(0.3 * t) > 0.5
    force[touching, 1] = 2 * (np.sin(0.3 * t[touching]) - 0.5)
    pose = np.hstack([position, np.tile([0, 0, 0, 1.0], (n, 1))])
    def encoded(msg_type: type, frame: str, values: np.ndarray) -> list[bytes]:
        codec = StampedCodec(msg_type, frame)
        return [codec.encode(s, v) for s, v in zip(stamps.tolist(), values.tolist())]

    streams = {
        '/measured_cp': ('geometry_msgs/msg/PoseStamped', encoded(PoseStamped, 'device', pose)),
        '/servo_cf': ('geometry_msgs/msg/WrenchStamped', encoded(WrenchStamped, 'device', force)),
        '/tool_pose': ('geometry_msgs/msg/PoseStamped', encoded(PoseStamped, 'scene', pose)),
        '/feedback_wrench': ('geometry_msgs/msg/WrenchStamped',
                             encoded(WrenchStamped, 'scene', force)),
        '/physics_step': ('geometry_msgs/msg/WrenchStamped',
                          encoded(WrenchStamped, 'scene', force)),
    }
    with SessionWriter(path, fsync=False) as writer:
        channel = {topic: writer.add_topic(topic, type_name, QOS)
                   for topic, (type_name, _) in streams.items()}
        for topic, type_name in (('/particles', 'sensor_msgs/msg/PointCloud2'),
                                 ('/rest_particles', 'sensor_msgs/msg/PointCloud2'),
                                 ('/rest_surfaces', 'visualization_msgs/msg/MarkerArray')):
            channel[topic] = writer.add_topic(topic, type_name, QOS)
        writer.add_metadata(SESSION_METADATA, {'session_id': 'synthetic',
                                               'session_format': SESSION_FORMAT})
        writer.add_metadata('parameters:/simulator', {'dt': '0.001'})
        writer.add_message(channel['/rest_particles'], T0, T0, bytes(serialize_message(
            point_cloud(rest, organ, T0, 'scene'))))
        writer.add_message(channel['/rest_surfaces'], T0, T0, surfaces.encode(rest, T0))
        for k in range(n):
            s = int(stamps[k])
            for j, (topic, (_, data)) in enumerate(streams.items()):
                writer.add_message(channel[topic], s + 100_000 + j * 1000, s, data[k], k + 1)
            if k % 100 == 0:
                contact = np.zeros(len(rest), bool)
                contact[:20] = touching[k]
                p = rest + rng.normal(scale=1e-5, size=rest.shape)
                p[contact, 1] -= 0.002
                writer.add_message(channel['/particles'], s + 300_000, s, bytes(
                    serialize_message(point_cloud(p, organ, s, 'scene', contact))), k + 1)
            if k % 1000 == 999:
                writer.flush_chunk()
    return len(rest)


def cpu_seconds(pid: int) -> float:
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def bench_grading() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'ten_minutes.mcap'
        particles = write_synthetic_session(path, 10.0)
        start = time.perf_counter()
        grade.grade_session(path)
        graded_s = time.perf_counter() - start
        start = time.perf_counter()
        graded = grade.grade(path, grade.load_rubric(grade.default_rubric_path()))
        write_reports(graded, Path(tmp))
        total_s = time.perf_counter() - start
        size = path.stat().st_size
    return {'grade_s_per_10min': round(graded_s, 2),
            'grade_and_report_s_per_10min': round(total_s, 2),
            'grade_input': f'synthetic 10 min, {size / 1e6:.0f} MB, {particles} particles'}


def bench_resimulation() -> dict:
    result = resimulate(SAMPLE)
    return {'resim_realtime_factor': round(result.realtime_factor, 2),
            'resim_steps_per_s': round(result.steps / result.wall_s, 1),
            'resim_exact': result.exact, 'resim_steps': result.steps,
            'resim_session_s': round(result.session_s, 2)}


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    warmup = 3.0
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', '59')
    with tempfile.TemporaryDirectory() as tmp:
        output = Path(tmp) / 'bench.mcap'
        recorder = subprocess.Popen(
            [sys.executable, '-m', 'haptic_anatomy.recorder_node', '--ros-args',
             '--params-file', str(REPO / 'config' / 'recorder.yaml'), '-p', f'output:={output}'],
            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        load = subprocess.Popen([sys.executable, __file__, '--load', str(seconds + warmup + 2)],
                                cwd=REPO, env=env)
        try:
            time.sleep(warmup)
            cpu0, wall0 = cpu_seconds(recorder.pid), time.monotonic()
            time.sleep(seconds)
            cpu1, wall1 = cpu_seconds(recorder.pid), time.monotonic()
            load.wait(timeout=30)
        finally:
            recorder.send_signal(signal.SIGINT)
            _, log = recorder.communicate(timeout=30)
            if load.poll() is None:
                load.send_signal(signal.SIGINT)
                load.wait(timeout=10)
        summary = read_summary(output)
        stats = summary.statistics
        duration = (stats.message_end_time - stats.message_start_time) / 1e9
        size = output.stat().st_size
    hz = {topic: round(count / duration, 1) for topic, count in summary.message_counts().items()}
    print(json.dumps({
        'recorder_cpu_percent': round(100 * (cpu1 - cpu0) / (wall1 - wall0), 2),
        'mb_per_minute': round(size / 1e6 / (duration / 60), 2),
        **bench_grading(), **bench_resimulation(),
        'recorded_hz': hz, 'recorded_s': round(duration, 2), 'file_mb': round(size / 1e6, 2),
        'load': '1 kHz PoseStamped (best effort) + 1 kHz WrenchStamped (reliable) + 58.8 Hz '
                '5000-point PointCloud2 (recorder keeps 10 Hz)',
        'note': 'CPU of one core; noisy shared machine',
    }))


if __name__ == '__main__':
    if len(sys.argv) > 2 and sys.argv[1] == '--load':
        publish_load(float(sys.argv[2]))
    else:
        main()
