"""Session benchmark: the recorder under the workstation's load.

A load process publishes device poses (measured_cp, PoseStamped) and wrenches (servo_cf,
WrenchStamped) at 1 kHz, best effort, and a 5000-point particle cloud (particles, PointCloud2) at
60 Hz; session_recorder records them with its default parameters (particles kept at 10 Hz, zstd
chunks of 1 s). Prints one JSON object: recorder_cpu_percent (of one core, user + system, all its
threads including Fast DDS's, over the measured window), mb_per_minute (file size over recorded
duration), recorded_hz per topic (did it keep up), and grade_s_per_10min and resim_realtime_factor
as null until grading and re-simulation exist. Noisy: 2 cores shared with whatever else runs.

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
from sensor_msgs.msg import PointCloud2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msgs_util.convert import point_cloud, pose_stamped, wrench_stamped  # noqa: E402
from msgs_util.nodes import STREAM_QOS  # noqa: E402
from msgs_util.reading import read_summary  # noqa: E402


def publish_load(seconds: float) -> None:
    """The load: 1 kHz pose and wrench, 60 Hz 5000-point cloud, for ``seconds``."""
    rclpy.init()
    node = rclpy.create_node('session_bench_load')
    poses = node.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
    wrenches = node.create_publisher(WrenchStamped, 'servo_cf', STREAM_QOS)
    clouds = node.create_publisher(PointCloud2, 'particles', STREAM_QOS)
    rng = np.random.default_rng(0)
    particles = rng.normal(scale=0.05, size=(5000, 3))
    organs = np.arange(5000) % 4
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        now = time.time_ns()
        t = k * 1e-3
        poses.publish(pose_stamped(np.array([0.01 * np.sin(t), 0.0, 0.1]),
                                   np.array([0, 0, 0, 1.0]), now, 'device'))
        wrenches.publish(wrench_stamped(np.array([0.0, 0.0, -np.sin(t)]), np.zeros(3), now,
                                        'device'))
        if k % 17 == 0:  # 58.8 Hz
            particles += rng.normal(scale=1e-4, size=particles.shape)
            clouds.publish(point_cloud(particles, organs, now, 'scene'))
        k += 1
        time.sleep(max(0.0, start + k * 1e-3 - time.monotonic()))
    node.destroy_node()
    rclpy.try_shutdown()


def cpu_seconds(pid: int) -> float:
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    warmup = 3.0
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', '59')
    with tempfile.TemporaryDirectory() as tmp:
        output = Path(tmp) / 'bench.mcap'
        recorder = subprocess.Popen(
            [sys.executable, '-m', 'msgs_util.recorder_node', '--ros-args',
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
        'grade_s_per_10min': None, 'resim_realtime_factor': None,
        'recorded_hz': hz, 'recorded_s': round(duration, 2), 'file_mb': round(size / 1e6, 2),
        'load': '1 kHz PoseStamped + 1 kHz WrenchStamped (best effort) + 58.8 Hz 5000-point '
                'PointCloud2 (recorder keeps 10 Hz)',
        'note': 'grade_s_per_10min and resim_realtime_factor: null until grading and '
                're-simulation exist (issue 5, later). CPU of one core, noisy shared machine.',
    }))


if __name__ == '__main__':
    if len(sys.argv) > 2 and sys.argv[1] == '--load':
        publish_load(float(sys.argv[2]))
    else:
        main()
