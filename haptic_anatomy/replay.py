"""Replay of a session file onto the ROS graph, as ``ros2 bag play`` does (rosbag2 has no wheel).

``haptic-anatomy replay FILE [--rate R] [--topics T ...] [--loop] [--delay S]`` publishes the
recorded CDR bytes as they are (no deserialisation) on their topics, at their recorded receive
times scaled by 1/R, with the QoS rosbag2 would offer: the recorded publishers' profile when they
all agree on the policies that matter for matching (reliability, durability, deadline, liveliness),
history keep-last 10; rosbag2's default (reliable, volatile) otherwise. A chunk that does not
decode is reported and skipped. The file must be a complete recording (``recover`` first) holding
the workstation's topics, or the topics named with ``--topics``.

Replay never publishes a recorded device command, whatever ``--topics`` says: a device driver only
subscribes, so no check of the graph finds it, and it would take them open loop, past the bridge's
safety filter. Held back (and counted on stderr) is every channel that :func:`device_command` names:
a topic named like one of the bridge's outputs (:data:`DEVICE_COMMAND_TOPICS`, in any namespace)
or of one of their message types (:data:`DEVICE_COMMAND_TYPES`, whatever the topic: a recording
names neither a topic's publisher nor the bridge's remaps). Replay refuses to start (exit 2,
before publishing anything) when a topic it would publish already has another publisher on the
ROS domain: a running workstation would take the recorded tool poses as live ones. To see them,
it watches the graph for :data:`~.nodes.DISCOVERY_SETTLE_S` (4 s) at every start. With
``--loop``, a round lasts at least :data:`MIN_ROUND_S` (a selection whose messages all have one
time, such as a latched topic alone, is sent once a second, not as fast as the CPU allows).
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

import rclpy
from rclpy.exceptions import InvalidTopicNameException
from rclpy.signals import SignalHandlerOptions
from rclpy.validate_full_topic_name import validate_full_topic_name

from msgs_util.convert import NS_PER_S
from msgs_util.nodes import DISCOVERY_SETTLE_S
from msgs_util.qos import publisher_qos
from msgs_util.session import reading
from msgs_util.session.definitions import DefinitionError, message_class
from soft_tissue_sim.errors import InputError

#: s to wait once every publisher sees its subscribers: discovery is two-sided, and a subscriber
#: that a publisher already sees may not have matched that publisher yet (a best-effort message
#: sent in between is lost to it).
MATCH_SETTLE_S = 0.3
#: shortest wall-clock s of a round with ``--loop``
MIN_ROUND_S = 1.0
#: --rate accepted: at the slowest a 1 h session lasts 1000 h, at the fastest 3.6 ms
RATES = (1e-3, 1e6)
#: The bridge's outputs, the device's force commands: last name component of their topics
DEVICE_COMMAND_TOPICS = ('servo_cf', 'servo_cf_wrench', 'servo_cf_array')
#: The message types of the bridge's outputs, (package, type)
DEVICE_COMMAND_TYPES = (('geometry_msgs', 'WrenchStamped'), ('geometry_msgs', 'Wrench'),
                        ('std_msgs', 'Float64MultiArray'))
_TYPE_NAME = re.compile(r'([^/]*)/(?:msg/)?([^/]*)')
#: Said on stderr and in --help
HELD_BACK = ('recorded device commands are never replayed, whatever --topics says: topics named '
             f'{", ".join(DEVICE_COMMAND_TOPICS)} (in any namespace) and every topic of type '
             + ', '.join(f'{p}/msg/{t}' for p, t in DEVICE_COMMAND_TYPES)
             + ' (the types of the bridge\'s force commands, under whatever remap it ran; '
             'the simulator\'s wrenches too), since a device driver would take them open loop')


def device_command(topic: str, type_name: str) -> bool:
    """Whether a recorded channel may hold the device's force commands: a topic whose last name
    is one of :data:`DEVICE_COMMAND_TOPICS`, or a type of :data:`DEVICE_COMMAND_TYPES`."""
    match = _TYPE_NAME.fullmatch(type_name)
    return (topic.rstrip('/').rpartition('/')[2] in DEVICE_COMMAND_TOPICS
            or (match is not None and match.groups() in DEVICE_COMMAND_TYPES))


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
        due = start + (message.log_time - first) / (rate * NS_PER_S)
        while (delay := due - time.monotonic()) > 0:
            time.sleep(min(delay, 3600.0))  # in steps: time.sleep overflows beyond 2**63 ns
        publishers[message.channel_id].publish(message.data)
        count += 1
    return count


def foreign_topics(node: Any, topics: list[str]) -> list[str]:
    """The ``topics`` (sorted) with a publisher of another node than ``node`` (whose name is
    unique: its own /rosout and /parameter_events count as its own)."""
    own = (node.get_name(), node.get_namespace())
    return sorted(topic for topic in topics
                  if any((e.node_name, e.node_namespace) != own
                         for e in node.get_publishers_info_by_topic(topic)))


def wait_for_graph(node: Any, created: float, publishers: list[Any], topics: list[str],
                   delay: float) -> None:
    """Wait for discovery: :data:`DISCOVERY_SETTLE_S` from ``created`` (monotonic s, before the
    node's creation) at least, and up to ``delay`` s for every publisher to be matched by a
    subscriber (then :data:`MATCH_SETTLE_S` more). InputError naming every topic of ``topics``
    that another node's publisher showed on (:func:`foreign_topics`), once DISCOVERY_SETTLE_S is
    over."""
    start = time.monotonic()
    matched_at = None
    foreign: set[str] = set()
    while True:
        foreign.update(foreign_topics(node, topics))
        now = time.monotonic()
        if foreign and now >= created + DISCOVERY_SETTLE_S:
            raise InputError(
                f'another node already publishes {", ".join(sorted(foreign))} on ROS domain '
                f'{node.context.get_domain_id()}: replaying would feed recorded poses into the '
                'live graph; stop the workstation, set another ROS_DOMAIN_ID, '
                'or leave these topics out with --topics')
        if matched_at is None and all(p.get_subscription_count() for p in publishers):
            matched_at = now
        settled = (now >= matched_at + MATCH_SETTLE_S if matched_at is not None
                   else now >= start + delay)
        if settled and now >= created + DISCOVERY_SETTLE_S:
            return
        time.sleep(0.02)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = HELD_BACK[0].upper() + HELD_BACK[1:] + '.'
    parser.add_argument('file', type=Path, help='session file (.mcap)')
    parser.add_argument('--rate', type=float, default=1.0,
                        help=f'playback speed factor (2: twice as fast; {RATES[0]:g} to '
                             f'{RATES[1]:g}; default 1)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='only these topics (default: every topic of the file)')
    parser.add_argument('--loop', action='store_true',
                        help=f'play again and again until Ctrl-C (a round lasts {MIN_ROUND_S:g} s '
                             'at least)')
    parser.add_argument('--delay', type=float, default=2.0,
                        help='s to wait at most, after creating the publishers, for each to be '
                             'matched by a subscriber (discovery; default 2; the check for '
                             'other publishers of the topics always takes '
                             f'{DISCOVERY_SETTLE_S:g} s)')


def run(args: argparse.Namespace) -> int:
    if not RATES[0] <= args.rate <= RATES[1]:
        raise InputError(f'--rate must be from {RATES[0]:g} to {RATES[1]:g}, not {args.rate}')
    if not args.delay >= 0:
        raise InputError(f'--delay must be >= 0, not {args.delay}')
    summary = reading.read_summary(args.file)
    plan, held_back, skipped = {}, [], []
    for channel_id, channel in reading.select_channels(summary, args.topics).items():
        type_name = summary.type_name(channel_id)
        if device_command(channel.topic, type_name):
            held_back.append(channel.topic)
            continue
        try:
            validate_full_topic_name(channel.topic)
        except InvalidTopicNameException as exc:
            skipped.append(f'{channel.topic!r}: not a topic name ({str(exc).splitlines()[0]})')
            continue
        try:
            plan[channel_id] = (channel.topic, message_class(type_name),
                                publisher_qos(channel.topic, reading.offered_qos(summary, channel)))
        except DefinitionError as exc:
            skipped.append(f'{channel.topic}: {exc}')
    if not plan:
        raise InputError(f'{args.file}: nothing to replay: ' + (
            HELD_BACK if held_back else 'no topic has a message type installed here')
            + ''.join(f'; {problem}' for problem in skipped))
    for problem in skipped:
        print(f'replay: skipping {problem}', file=sys.stderr)
    if held_back:
        print(f'replay: not replaying {len(held_back)} topics ({", ".join(sorted(held_back))}): '
              f'{HELD_BACK}', file=sys.stderr)

    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # ends like Ctrl-C
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        created = time.monotonic()
        # named for this process: another replay's node is another node
        node = rclpy.create_node(f'session_replay_{os.getpid()}', start_parameter_services=False)
        publishers = {cid: node.create_publisher(cls, topic, qos)
                      for cid, (topic, cls, qos) in plan.items()}
        wait_for_graph(node, created, list(publishers.values()),
                       sorted({topic for topic, _, _ in plan.values()}), args.delay)
        reported: set[str] = set()

        def on_problem(problem: str) -> None:
            if problem not in reported:
                reported.add(problem)
                print(f'replay: {problem}', file=sys.stderr)

        rounds = total = 0
        started = time.monotonic()
        while True:
            round_start = time.monotonic()
            played = play(summary, publishers, args.rate, on_problem)
            total += played
            rounds += 1
            if not args.loop or played == 0:
                break
            time.sleep(max(0.0, round_start + MIN_ROUND_S - time.monotonic()))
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
