"""Replay of a session file onto the ROS graph, as ``ros2 bag play`` does (rosbag2 has no wheel).

``haptic-anatomy replay FILE [--rate R] [--topics T ...] [--loop] [--delay S]`` publishes the
recorded CDR bytes as they are (no deserialisation) on their topics, at their recorded receive
times scaled by 1/R, with the QoS rosbag2 would offer: the recorded publishers' profile when they
all agree on the policies that matter for matching (reliability, durability, deadline, liveliness),
history keep-last 10; rosbag2's default (reliable, volatile) otherwise. A chunk that does not
decode is reported and skipped. The file must be a complete recording (``recover`` first) holding
the workstation's topics, or the topics named with ``--topics``.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

import rclpy
from rclpy.signals import SignalHandlerOptions

from soft_tissue_sim.errors import InputError

from . import reading
from .convert import NS_PER_S
from .qos import publisher_qos
from .recording import DefinitionError, message_class

#: s to wait once every publisher sees its subscribers: discovery is two-sided, and a subscriber
#: that a publisher already sees may not have matched that publisher yet (a best-effort message
#: sent in between is lost to it).
MATCH_SETTLE_S = 0.3


def play(summary: reading.Summary, publishers: dict[int, Any], rate: float,
         on_problem: Callable[[str], None]) -> int:
    """Publish the messages of ``publishers``' channels once, timed by log time / ``rate``;
    returns how many were published."""
    first = None
    start = time.monotonic()
    count = 0
    for message in reading.iter_messages(summary, publishers, on_problem):
        if first is None:
            first = message.log_time
        delay = start + (message.log_time - first) / (rate * NS_PER_S) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        publishers[message.channel_id].publish(message.data)
        count += 1
    return count


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('file', type=Path, help='session file (.mcap)')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback speed factor (2: twice as fast; default 1)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='only these topics (default: every topic of the file)')
    parser.add_argument('--loop', action='store_true', help='play again and again until Ctrl-C')
    parser.add_argument('--delay', type=float, default=2.0,
                        help='s to wait at most, after creating the publishers, for each to be '
                             'matched by a subscriber (discovery; default 2)')


def run(args: argparse.Namespace) -> int:
    if not args.rate > 0:
        raise InputError(f'--rate must be > 0, not {args.rate}')
    if not args.delay >= 0:
        raise InputError(f'--delay must be >= 0, not {args.delay}')
    summary = reading.read_summary(args.file)
    plan = {}
    for channel_id, channel in reading.select_channels(summary, args.topics).items():
        type_name = summary.type_name(channel_id)
        try:
            plan[channel_id] = (channel.topic, message_class(type_name),
                                publisher_qos(channel.topic, reading.offered_qos(summary, channel)))
        except DefinitionError as exc:
            print(f'replay: skipping {channel.topic}: {exc}', file=sys.stderr)
    if not plan:
        raise InputError(f'{args.file}: none of its topics has a message type installed here')

    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # ends like Ctrl-C
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node('session_replay', start_parameter_services=False)
        publishers = {cid: node.create_publisher(cls, topic, qos)
                      for cid, (topic, cls, qos) in plan.items()}
        deadline = time.monotonic() + args.delay
        while time.monotonic() < deadline and not all(
                p.get_subscription_count() for p in publishers.values()):
            time.sleep(0.02)
        if all(p.get_subscription_count() for p in publishers.values()):
            time.sleep(MATCH_SETTLE_S)
        reported: set[str] = set()

        def on_problem(problem: str) -> None:
            if problem not in reported:
                reported.add(problem)
                print(f'replay: {problem}', file=sys.stderr)

        rounds = total = 0
        started = time.monotonic()
        while True:
            played = play(summary, publishers, args.rate, on_problem)
            total += played
            rounds += 1
            if not args.loop or played == 0:
                break
        time.sleep(0.1)  # let reliable messages reach their subscribers
        print(f'replayed {total} messages on {len(publishers)} topics'
              + (f' in {rounds} rounds' if rounds > 1 else '')
              + f' in {time.monotonic() - started:.2f} s')
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        signal.signal(signal.SIGTERM, previous)
