"""Publish stall: how long a 1 kHz publisher is held when its subscriber is stopped or killed.

This process publishes device poses (``measured_cp``, ``STREAM_QOS``) at about 1 kHz to a child
process that subscribes to them and answers each with a ``servo_cf`` wrench (``COMMAND_QOS``), as
the bridge does for the virtual device. ``--trials`` times it signals the child (SIGSTOP, then
SIGCONT after 0.3 s; or SIGKILL, then a new child) and measures the longest ``publish()`` call in
the 0.3 s after the signal, and the longest gap of a second thread sleeping 1 ms at a time (which
shows whether the GIL was held meanwhile). Prints one JSON object:

- ``longest_publish_ms``: per trial; ``held_trials``: how many exceeded 100 ms
- ``longest_thread_gap_ms``: over the whole run

    .venv/bin/python bench/publish_stall.py [--signal stop|kill] [--trials N] [--domain-id N]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
from geometry_msgs.msg import PoseStamped, WrenchStamped  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from msgs_util.nodes import STREAM_QOS  # noqa: E402

#: the child: answers each pose with a wrench, as the bridge does
ANSWERER = f'''
import sys
sys.path.insert(0, {str(REPO)!r})
import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from msgs_util.nodes import COMMAND_QOS, STREAM_QOS
rclpy.init()
node = Node('answerer')
pub = node.create_publisher(WrenchStamped, 'servo_cf', COMMAND_QOS)
node.create_subscription(PoseStamped, 'measured_cp', lambda m: pub.publish(WrenchStamped()),
                         STREAM_QOS)
executor = EventsExecutor()
executor.add_node(node)
while True:
    executor.spin_once(timeout_sec=0.05)
'''


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--signal', choices=('stop', 'kill'), default='stop')
    parser.add_argument('--trials', type=int, default=30)
    parser.add_argument('--domain-id', type=int, default=None)
    args = parser.parse_args()
    if args.domain_id is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    rclpy.init()
    node = Node('publisher')
    pub = node.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
    answers = [0]
    node.create_subscription(WrenchStamped, 'servo_cf',
                             lambda m: answers.__setitem__(0, answers[0] + 1), STREAM_QOS)
    executor = EventsExecutor()
    executor.add_node(node)

    def publish_for(seconds: float) -> float:
        """Publish and spin for ``seconds``; the longest publish() call (s)."""
        longest, end = 0.0, time.monotonic() + seconds
        while time.monotonic() < end:
            start = time.monotonic()
            pub.publish(PoseStamped())
            longest = max(longest, time.monotonic() - start)
            executor.spin_once(timeout_sec=0.0005)
        return longest

    def start_child() -> subprocess.Popen:
        child = subprocess.Popen([sys.executable, '-c', ANSWERER])
        answers[0] = 0
        end = time.monotonic() + 30.0
        while answers[0] < 100 and time.monotonic() < end:
            publish_for(0.01)
        return child

    gaps = [0.0]
    done = threading.Event()

    def sleeper() -> None:
        last = time.monotonic()
        while not done.is_set():
            time.sleep(0.001)
            now = time.monotonic()
            gaps[0], last = max(gaps[0], now - last), now

    child = start_child()
    thread = threading.Thread(target=sleeper)
    thread.start()
    held = []
    try:
        for _ in range(args.trials):
            publish_for(0.2)
            child.send_signal(signal.SIGSTOP if args.signal == 'stop' else signal.SIGKILL)
            held.append(publish_for(0.3))
            if args.signal == 'stop':
                child.send_signal(signal.SIGCONT)
            else:
                child.wait()
                child = start_child()
    finally:
        done.set()
        thread.join()
        child.send_signal(signal.SIGCONT)
        child.kill()
        child.wait()
    print(json.dumps({'signal': args.signal, 'trials': args.trials,
                      'longest_publish_ms': [round(h * 1e3, 1) for h in held],
                      'held_trials': sum(h > 0.1 for h in held),
                      'longest_thread_gap_ms': round(gaps[0] * 1e3, 1)}))


if __name__ == '__main__':
    main()
