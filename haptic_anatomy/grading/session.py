"""Reading a session file for grading: the :class:`Session` (steps, tool poses, particle
frames, rest particles and surfaces, events) of an MCAP file of session format 1, as
``session_recorder`` writes it.

Times are int ns receive times (the log time the recorder gave each message); positions in m,
forces in N, scene frame. Bad input raises :class:`SessionError` or
:class:`~msgs_util.session.reading.RecordingFileError` (InputErrors).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rclpy.serialization import deserialize_message
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msgs_util.convert import (NS_PER_S, point_cloud_arrays, pose_stamped_arrays, stamp_ns,
                               wrench_stamped_arrays)
from msgs_util.session.reading import (Problems, RecordingFileError, Summary, iter_messages,
                                       read_channels, read_summary, recorded_losses,
                                       recorded_parameters, session_metadata, topic_channels)
from soft_tissue_sim.errors import InputError


#: Topics grading needs (matched by their last name component), and their types.
REQUIRED_TOPICS = {'physics_step': 'geometry_msgs/msg/WrenchStamped',
                   'tool_pose': 'geometry_msgs/msg/PoseStamped',
                   'particles': 'sensor_msgs/msg/PointCloud2',
                   'rest_particles': 'sensor_msgs/msg/PointCloud2',
                   'rest_surfaces': 'visualization_msgs/msg/MarkerArray'}
EVENTS_TOPIC = 'simulator_events'
#: m, a surface vertex further than this from every rest particle is reported
VERTEX_TOLERANCE_M = 1e-5


class SessionError(InputError):
    """A session file that cannot be graded (not a workstation session, older format, no data)."""



@dataclass
class Session:
    """What grading reads from a session file (times: int ns receive times, the messages' log
    times, unless named ``_s``).

    step_times (n,), step_forces (n, 3) N: the physics steps in receive order;
    tool_times (m,), tool_positions (m, 3) m: the tool poses in receive order;
    frame_times (f,), frame_stamps (f,) header stamps, frame_organs (f, k) bool (organs in
    contact), frame_indentation (f, k) m: the particle frames in receive order;
    rest_positions (p, 3) m, rest_organs (p,) organ index; organ_names, organ_colors (k, 4);
    surfaces: per organ (t, 3) int, rest particle index of each triangle corner;
    dt_s: the simulator's step; physics_rate_hz: its configured steps per wall second (None if
    not recorded); events: event name -> count; warnings: text.
    """
    path: Path
    summary: Summary
    metadata: dict[str, str]
    session_id: str
    dt_s: float
    physics_rate_hz: float | None
    step_times: np.ndarray
    step_forces: np.ndarray
    tool_times: np.ndarray
    tool_positions: np.ndarray
    tool_frames: tuple[str, ...]
    frame_times: np.ndarray
    frame_stamps: np.ndarray
    frame_organs: np.ndarray
    frame_indentation: np.ndarray
    rest_positions: np.ndarray
    rest_organs: np.ndarray
    organ_names: list[str]
    organ_colors: np.ndarray
    surfaces: list[np.ndarray]
    events: dict[str, int]
    warnings: list[str]


def _check_session(summary: Summary) -> tuple[dict[str, str], dict[str, int]]:
    """(session metadata, topic name -> channel id) of a gradable file: the topics of
    :data:`REQUIRED_TOPICS` of their types, with messages, and :data:`EVENTS_TOPIC` if recorded;
    SessionError or RecordingFileError naming what is missing."""
    path = summary.path
    meta = session_metadata(summary)
    channels = topic_channels(summary, REQUIRED_TOPICS, [EVENTS_TOPIC])
    for name, type_name in REQUIRED_TOPICS.items():
        found = summary.type_name(channels[name].id)
        if found != type_name:
            raise SessionError(f'{path}: topic {channels[name].topic} is of type '
                               f'{found or "unknown"}, not {type_name}')
    counts = summary.message_counts()
    empty = [channels[n].topic for n in REQUIRED_TOPICS if not counts.get(channels[n].topic)]
    if summary.statistics is not None and empty:
        raise SessionError(f'{path}: no messages on {", ".join(empty)}: nothing to grade')
    return meta, {name: channel.id for name, channel in channels.items()}


def _session_id(meta: dict[str, str], path: Path) -> str:
    """The session id, safe as a file name (the file's stem if the metadata has none)."""
    return safe_name(meta.get('session_id') or path.stem)


def _positive(parameters: dict, name: str) -> float | None:
    """A recorded parameter as a finite number > 0, else None."""
    try:
        value = float(parameters[name])
    except (KeyError, ValueError, TypeError):
        return None
    return value if math.isfinite(value) and value > 0 else None


def _simulator_timing(summary: Summary, times: np.ndarray,
                      warnings: list[str]) -> tuple[float, float | None]:
    """The simulator's ``dt`` (s; else the median step interval) and ``physics_rate`` (Hz;
    else None) from its recorded parameters, with a warning for each that is not recorded."""
    try:
        parameters = recorded_parameters(summary, 'simulator')
    except RecordingFileError:
        parameters = {}
    dt, rate = _positive(parameters, 'dt'), _positive(parameters, 'physics_rate')
    if rate is None:
        warnings.append('no valid simulator parameter physics_rate in the recording: the '
                        'physics rate reached is not compared with it')
    if dt is not None:
        return dt, rate
    steps = np.diff(times)
    steps = steps[steps > 0]
    dt = float(np.median(steps)) / NS_PER_S if len(steps) else 1e-3
    warnings.append(f'no valid simulator parameter dt in the recording: a step is taken as '
                    f'{dt:g} s (the median interval)')
    return dt, rate


def _surfaces(markers: MarkerArray, rest: np.ndarray, organs: int,
              warnings: list[str]) -> tuple[list[str], np.ndarray, list[np.ndarray]]:
    """Organ names, colours (k, 4) and triangles (rest particle indices) from /rest_surfaces."""
    names = [f'organ_{o}' for o in range(organs)]
    colors = np.tile([0.6, 0.6, 0.6, 1.0], (organs, 1))
    triangles = [np.zeros((0, 3), np.int64) for _ in range(organs)]
    tree = cKDTree(rest)
    seen = set()
    for marker in markers.markers:
        if not 0 <= marker.id < organs:
            warnings.append(f'/rest_surfaces: marker {marker.ns!r} has id {marker.id}, not an '
                            f'organ index (0..{organs - 1}); ignored')
            continue
        seen.add(marker.id)
        names[marker.id] = marker.ns or names[marker.id]
        c = marker.color
        colors[marker.id] = (c.r, c.g, c.b, c.a if c.a > 0 else 1.0)
        corners = np.array([(p.x, p.y, p.z) for p in marker.points], np.float64).reshape(-1, 3)
        corners = corners[:len(corners) // 3 * 3]
        if not len(corners):
            continue
        distance, index = tree.query(corners)
        far = int(np.count_nonzero(distance > VERTEX_TOLERANCE_M))
        if far:
            warnings.append(f'/rest_surfaces: {far} vertices of {names[marker.id]} are not at a '
                            'rest particle; drawn at the nearest one')
        triangles[marker.id] = index.reshape(-1, 3).astype(np.int64)
    for o in sorted(set(range(organs)) - seen):
        warnings.append(f'/rest_surfaces: no marker for organ index {o}: named {names[o]}, '
                        'not drawn')
    return names, colors, triangles


def read_session(path: str | os.PathLike) -> Session:
    """Read what grading needs from a session file, in two passes over its chunks (the rest
    topics and events, whose chunks the indexes find, then steps, poses and particle frames).
    RecordingFileError or SessionError for a file that cannot be graded."""
    path = Path(path)
    summary = read_summary(path)
    meta, ids = _check_session(summary)
    warnings = [f'{path.name}: {p}' for p in summary.problems]
    problems = Problems()

    def on_problem(text: str) -> None:
        problems(text.replace(str(path), path.name))  # the same report wherever the file is

    for topic, loss in sorted((recorded_losses(summary, on_problem) or {}).items()):
        if loss.lost:
            warnings.append(f'{loss.lost} messages of {topic} lost by the recorder ({loss.gaps} '
                            f"gap{'s' * (loss.gaps != 1)} in its publishers' sequence numbers)")
    rest_msg = markers = None
    events: Counter[str] = Counter()
    bad_events = 0
    first_ids = [ids['rest_particles'], ids['rest_surfaces']] + (
        [ids[EVENTS_TOPIC]] if EVENTS_TOPIC in ids else [])
    for message in iter_messages(summary, first_ids, on_problem):
        try:
            if message.channel_id == ids['rest_particles'] and rest_msg is None:
                rest_msg = deserialize_message(message.data, PointCloud2)
            elif message.channel_id == ids['rest_surfaces'] and markers is None:
                markers = deserialize_message(message.data, MarkerArray)
            elif message.channel_id == ids.get(EVENTS_TOPIC):
                event = json.loads(deserialize_message(message.data, String).data)
                events[str(event['event'])] += 1
        except (RuntimeError, ValueError, KeyError, TypeError):
            if message.channel_id != ids.get(EVENTS_TOPIC):
                raise SessionError(f'{path}: its {summary.channels[message.channel_id].topic} '
                                   'message does not decode') from None
            bad_events += 1
    for topic, found in (('rest_particles', rest_msg), ('rest_surfaces', markers)):
        if found is None:
            raise SessionError(f'{path}: no readable message on {topic} (its chunk is '
                               f'corrupt: {"; ".join(problems)})')
    if bad_events:
        warnings.append(f'{bad_events} {EVENTS_TOPIC} messages are not event JSON; ignored')
    try:
        rest, rest_organs, _ = point_cloud_arrays(rest_msg)
    except (ValueError, KeyError) as exc:
        raise SessionError(f'{path}: /rest_particles is not a particle cloud ({exc})') from None
    if not len(rest) or not np.isfinite(rest).all():
        raise SessionError(f'{path}: /rest_particles holds {len(rest)} particles'
                           + (' with non-finite positions' if len(rest) else ''))
    organs = int(rest_organs.max()) + 1
    names, colors, triangles = _surfaces(markers, rest, organs, warnings)

    frame_times, frame_stamps, frame_organs, frame_indentation = [], [], [], []
    bad_frames = 0
    step_id, pose_id, particles_id = ids['physics_step'], ids['tool_pose'], ids['particles']
    streams = read_channels(summary, [step_id, pose_id, particles_id], on_problem)
    steps, step_sequence = streams[step_id].data, streams[step_id].sequences
    poses = streams[pose_id].data
    for log_time, data in zip(streams[particles_id].log_times.tolist(),
                              streams[particles_id].data):
        try:
            cloud = deserialize_message(data, PointCloud2)
            positions, _, contact = point_cloud_arrays(cloud)
        except (RuntimeError, ValueError, KeyError):
            bad_frames += 1
            continue
        if len(positions) != len(rest):
            bad_frames += 1
            continue
        held = np.flatnonzero(contact)
        in_contact = np.zeros(organs, bool)
        indentation = np.zeros(organs)
        if len(held):
            in_contact[rest_organs[held]] = True
            np.maximum.at(indentation, rest_organs[held],
                          np.linalg.norm(positions[held] - rest[held], axis=1))
        frame_times.append(log_time)
        frame_stamps.append(stamp_ns(cloud.header.stamp))
        frame_organs.append(in_contact)
        frame_indentation.append(indentation)
    warnings += problems
    if bad_frames:
        warnings.append(f'{bad_frames} /particles frames do not decode or do not hold the '
                        f'{len(rest)} particles of /rest_particles; ignored')

    step_arrays = wrench_stamped_arrays(steps)
    pose_arrays = pose_stamped_arrays(poses)
    usable = {}
    for topic, arrays in (('/physics_step', step_arrays), ('/tool_pose', pose_arrays)):
        usable[topic] = arrays.valid & np.isfinite(arrays.values).all(axis=1)
        bad = int(np.count_nonzero(~usable[topic]))
        if bad:
            warnings.append(f'{bad} {topic} messages are malformed or hold non-finite values; '
                            'ignored')
        if not usable[topic].any():
            raise SessionError(f'{path}: no readable {topic} message: nothing to grade')
    keep = usable['/physics_step']
    order = np.argsort(streams[step_id].log_times[keep], kind='stable')
    step_times = streams[step_id].log_times[keep][order]
    step_forces = step_arrays.values[keep][order, :3]
    jumps = np.diff(np.sort(np.asarray(step_sequence, np.int64)[keep]))
    lost = int((jumps[jumps > 1] - 1).sum())
    if (jumps == 0).any():
        warnings.append('/physics_step sequence numbers repeat: the simulator restarted during '
                        'the recording; the metrics cover every recorded step')
    if lost:
        warnings.append(f'{lost} physics steps are not in the recording (gaps in the '
                        '/physics_step sequence numbers); the metrics cover the recorded steps')
    keep = usable['/tool_pose']
    tool_times, first = np.unique(streams[pose_id].log_times[keep], return_index=True)
    tool_positions = pose_arrays.values[keep][first, :3]
    if not frame_times:
        raise SessionError(f'{path}: no readable /particles frame: nothing to grade')
    frame_order = np.argsort(np.asarray(frame_times, np.int64), kind='stable')
    dt, rate = _simulator_timing(summary, step_times, warnings)
    return Session(
        path=path, summary=summary, metadata=meta, session_id=_session_id(meta, path),
        dt_s=dt, physics_rate_hz=rate, step_times=step_times,
        step_forces=step_forces, tool_times=tool_times,
        tool_positions=tool_positions, tool_frames=pose_arrays.frame_ids,
        frame_times=np.asarray(frame_times, np.int64)[frame_order],
        frame_stamps=np.asarray(frame_stamps, np.int64)[frame_order],
        frame_organs=np.array(frame_organs)[frame_order],
        frame_indentation=np.array(frame_indentation)[frame_order],
        rest_positions=rest, rest_organs=rest_organs, organ_names=names, organ_colors=colors,
        surfaces=triangles, events=dict(sorted(events.items())), warnings=warnings)


def frame_positions(session: Session, frame: int) -> np.ndarray | None:
    """Particle positions (p, 3) m of particle frame ``frame`` (index into the sorted frames),
    read again from the one chunk that holds it; None if it cannot be read."""
    summary = session.summary
    log_time, stamp = session.frame_times[frame], session.frame_stamps[frame]
    chunks = [c for c in summary.chunk_indexes
              if c.message_start_time <= log_time <= c.message_end_time]
    particles = topic_channels(summary, ['particles'])['particles'].id
    for message in iter_messages(dataclasses.replace(summary, chunk_indexes=chunks),
                                 [particles], on_problem=lambda _: None):
        if message.log_time != log_time:
            continue
        cloud = deserialize_message(message.data, PointCloud2)
        if stamp_ns(cloud.header.stamp) == stamp:
            return point_cloud_arrays(cloud)[0]
    return None


def safe_name(text: str) -> str:
    """``text`` as a file name: characters other than letters, digits, ``._-`` replaced by
    ``_``, no leading dot ('session' if nothing is left)."""
    return re.sub(r'[^A-Za-z0-9._-]', '_', text).lstrip('.') or 'session'
