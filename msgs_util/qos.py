"""QoS profiles <-> the dicts of rosbag2's ``offered_qos_profiles`` metadata.

The recorder writes the publishers' profiles of each topic (:func:`profile_dict`, then
:func:`.session.qos_yaml.qos_profiles_yaml`); replay reads them back into the profile to publish
with (:func:`publisher_qos`), as ``ros2 bag play`` does (docs/sessions.md).
"""
from __future__ import annotations

import enum
from typing import Any

from rclpy.duration import Duration, Infinite
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)

from soft_tissue_sim.errors import InputError

from .convert import NS_PER_S

#: Infinite durations as Foxy-era rmw implementations wrote them; rosbag2 reads them as infinite
#: (today's, int64 ns at their largest, are rclpy's Infinite as they are).
_FOXY_INFINITE = {(2147483647, 4294967295), (2147483647, 2147483647)}
_MATCHING = ('reliability', 'durability', 'deadline', 'liveliness', 'liveliness_lease_duration')


def _policy(kind: type[enum.Enum], value: Any, topic: str, key: str) -> enum.Enum:
    try:
        policy = kind(value) if isinstance(value, int) else kind[str(value).upper()]
    except (KeyError, ValueError):
        raise InputError(f'topic {topic}: recorded QoS {key} {value!r} is not a '
                         f'{kind.__name__}') from None
    return kind.SYSTEM_DEFAULT if policy.name == 'UNKNOWN' else policy


def publisher_qos(topic: str, profiles: list[dict]) -> QoSProfile:
    """QoS profile to replay ``topic`` with, from its recorded offered_qos_profiles, as
    :func:`.session.reading.offered_qos` gives them (every key present:
    :func:`.session.qos_yaml.parse_qos_profiles`). InputError naming the topic and the key for a
    value that is no policy, or no duration (not sec and nsec, negative, or beyond int64 ns)."""
    agree = bool(profiles) and all(
        {k: p[k] for k in _MATCHING} == {k: profiles[0][k] for k in _MATCHING}
        for p in profiles)
    if not agree:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10)
    p = profiles[0]

    def duration(key: str) -> Duration:
        value = p[key]
        try:
            sec, nsec = int(value['sec']), int(value['nsec'])
        except (KeyError, TypeError, ValueError):
            raise InputError(f'topic {topic}: recorded QoS {key} {value!r} is not '
                             '{sec, nsec}') from None
        if (sec, nsec) in _FOXY_INFINITE:
            return Infinite
        ns = sec * NS_PER_S + nsec
        if not 0 <= ns <= Infinite.nanoseconds:
            raise InputError(f'topic {topic}: recorded QoS {key} {value!r} is ' + (
                'negative' if ns < 0 else 'longer than a duration holds (int64 ns)'))
        return Duration(nanoseconds=ns)

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=10,
        reliability=_policy(ReliabilityPolicy, p['reliability'], topic, 'reliability'),
        durability=_policy(DurabilityPolicy, p['durability'], topic, 'durability'),
        deadline=duration('deadline'), lifespan=duration('lifespan'),
        liveliness=_policy(LivelinessPolicy, p['liveliness'], topic, 'liveliness'),
        liveliness_lease_duration=duration('liveliness_lease_duration'),
        avoid_ros_namespace_conventions=bool(p['avoid_ros_namespace_conventions']))


def profile_dict(qos: QoSProfile) -> dict[str, Any]:
    """A QoS profile in the form :func:`.session.qos_yaml.qos_profiles_yaml` writes (rmw policy
    names, durations as (sec, nsec))."""
    def duration(d: Duration) -> tuple[int, int]:
        return divmod(d.nanoseconds, NS_PER_S)
    return {'history': qos.history.name.lower(), 'depth': qos.depth,
            'reliability': qos.reliability.name.lower(),
            'durability': qos.durability.name.lower(), 'deadline': duration(qos.deadline),
            'lifespan': duration(qos.lifespan), 'liveliness': qos.liveliness.name.lower(),
            'liveliness_lease_duration': duration(qos.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': qos.avoid_ros_namespace_conventions}
