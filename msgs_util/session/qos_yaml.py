"""The ``offered_qos_profiles`` text of a channel, as rosbag2 (yaml-cpp, version 9) writes it.

A profile is a dict of rmw policy names ('keep_last', 'best_effort', 'transient_local', ...),
``depth`` (int), durations as (sec, nsec) ints when written and as mappings of sec and nsec when
read, and ``avoid_ros_namespace_conventions`` (bool).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import yaml

from soft_tissue_sim.errors import yaml_problem

#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it (sec, nsec).
INFINITE_DURATION = (9223372036, 854775807)


def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """``offered_qos_profiles`` text, byte for byte as rosbag2 (yaml-cpp, version 9) writes it.

    profiles : dicts with history, reliability, durability, liveliness (policy names as rmw spells
        them: 'keep_last', 'best_effort', 'transient_local', 'automatic', ...), depth (int),
        deadline, lifespan, liveliness_lease_duration ((sec, nsec) ints) and
        avoid_ros_namespace_conventions (bool)
    """
    if not profiles:
        return '[]'
    items = []
    for p in profiles:
        lines = [f"- history: {p['history']}", f"  depth: {int(p['depth'])}",
                 f"  reliability: {p['reliability']}", f"  durability: {p['durability']}"]
        for key in ('deadline', 'lifespan'):
            sec, nsec = p[key]
            lines += [f'  {key}:', f'    sec: {int(sec)}', f'    nsec: {int(nsec)}']
        sec, nsec = p['liveliness_lease_duration']
        lines += [f"  liveliness: {p['liveliness']}", '  liveliness_lease_duration:',
                  f'    sec: {int(sec)}', f'    nsec: {int(nsec)}',
                  '  avoid_ros_namespace_conventions: '
                  + ('true' if p['avoid_ros_namespace_conventions'] else 'false')]
        items.append('\n'.join(lines))
    return '\n'.join(items)


#: What every profile of an ``offered_qos_profiles`` text holds (as :func:`qos_profiles_yaml`
#: writes it; the durations as mappings of sec and nsec).
_QOS_KEYS = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
             'liveliness_lease_duration', 'avoid_ros_namespace_conventions')
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def parse_qos_profiles(text: str) -> list[dict]:
    """The profiles of an ``offered_qos_profiles`` text ('' holds none); ValueError if it is not a
    YAML list of QoS profiles (mappings of :data:`_QOS_KEYS`, durations of sec and nsec)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError as exc:
        raise ValueError(f'offered_qos_profiles is not YAML ({yaml_problem(exc)})') from None
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise ValueError('offered_qos_profiles is not a list of QoS profiles')
    for k, profile in enumerate(profiles):
        missing = [key for key in _QOS_KEYS if key not in profile]
        missing += [f'{key}.{part}' for key in _QOS_DURATIONS if key in profile
                    for part in ('sec', 'nsec')
                    if not isinstance(profile[key], dict) or part not in profile[key]]
        if missing:
            raise ValueError(f'offered_qos_profiles: profile {k + 1} has no {", ".join(missing)}')
    return profiles
