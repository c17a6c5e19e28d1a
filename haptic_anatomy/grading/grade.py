"""Grading of recorded sessions: ``haptic-anatomy grade FILE... [--rubric R.yaml] [--out DIR]``.

Per session file (MCAP, session format 1, as ``session_recorder`` writes it: ``/physics_step``,
``/tool_pose``, ``/particles``, ``/rest_particles``, ``/rest_surfaces``, ``/simulator_events``,
the simulator's parameters): the metrics below, a pass or fail per rubric item,
``<out>/<session_id>.json`` (deterministic: the same file and rubric give byte-identical JSON;
floats to 6 significant digits) and a self-contained ``<out>/<session_id>.html``
(:mod:`.report`); several files also give ``<out>/sessions.csv``, one row per session.
:func:`grade_session` gives the JSON report as a dict (``bench/sessions.py``).

Definitions (SI units). Times are receive times: the log time the recorder gave each message
(when the middleware delivered it), in s from the first physics step. Header stamps order
nothing: they follow the device's clock, which repeats a stamp while the device sends no pose
(the simulator steps on at the last one) and may jump back (a restarted driver).

- **Steps.** Each ``/physics_step`` message is one physics step, with force F (the tissue on the
  tool = on the hand, scene frame). A step lasts until the next step is received, at most
  :data:`~msgs_util.session.recording.MAX_CONTACT_GAP_S` (a longer gap is a pause or a stall
  and counts no more); the last step lasts the simulator's ``dt``. Every time below is a sum of
  step durations. **Duration**: from the first step to the end of the last step (pauses
  included).
- **In contact.** A step is in contact iff its force is not exactly zero (the simulator sends
  exactly zero out of contact). A **contact** is a run of steps in contact, split where no step
  was received for more than ``MAX_CONTACT_GAP_S``; runs separated by less than the rubric's
  ``contact_debounce_s`` count as one (the tool bounced).
- **Organs in contact.** A ``/particles`` frame holds an organ in contact if any of its particles
  has ``contact`` = 1. Particle frames come at 10 Hz, steps at 1 kHz, so each step in contact is
  attributed to the organs of the frame nearest to it in time *within its own contact* (a run
  split at gaps, as above: a frame of another contact, or of no contact, says nothing about
  it): the organ set is resolved to a frame period (0.1 s), contact time to a step (1 ms). A
  contact in which no frame shows contact (a touch shorter than a frame period) is attributed
  to the organ of the rest particle nearest to the tool reference point at each step. Steps
  held on two organs count for both.
- **Forces.** Peak, mean and RMS of |F| over all steps and over the steps in contact (mean and
  RMS weighted by step duration). **Time above safe force** of an organ: duration of its steps
  in contact with |F| above its rubric ``safe_force_n``.
- **Indentation** of an organ: the largest displacement from ``/rest_particles`` of any of its
  particles with ``contact`` = 1, over all ``/particles`` frames (0 if never in contact), m.
- **Tool path** (``/tool_pose``, scene frame): the positions are split where poses are missing
  for more than :data:`TRACK_GAP_S`, resampled at :data:`RESAMPLE_HZ` (linear interpolation) and
  low-passed (zero-phase 4th-order Butterworth at :data:`LOWPASS_HZ`, which removes the
  device's 1 kHz jitter and quantisation without touching hand motion, below about 8 Hz).
  Path length = sum of the distances between samples; mean speed = length / tracked time; max
  speed = largest sample speed (central differences).
- **Smoothness**: SPARC, the spectral arc length of the speed profile (Balasubramanian et al.,
  IEEE Trans Biomed Eng 59:2126, 2012; "On the analysis of movement smoothness", J NeuroEng
  Rehabil 12:112, 2015), with the 2015 paper's recommended parameters (cut-off 10 Hz,
  amplitude threshold 0.05, zero padding 4). It is defined per movement, so the filtered speed
  is cut into movements (:func:`movements`: runs above :data:`MOVEMENT_SPEED_M_S` lasting at
  least :data:`MIN_MOVEMENT_S`, reaching out on both sides while the speed keeps falling), each
  movement's SPARC is computed on the speed at :data:`SPARC_HZ`, and the session's smoothness
  is their duration-weighted mean (null without a movement). 0 is smoothest; a minimum-jerk
  reach scores about -1.4 whatever its size and speed, one with a 1 mm tremor at 6 Hz about
  -2.2.
  SPARC is insensitive to measurement noise (unlike jerk-based measures, which need a third
  derivative of 1 kHz positions).

Bad input (:class:`SessionError`, :class:`RubricError`, :class:`~.reading.RecordingFileError`:
all InputErrors, exit status 2): missing, foreign, truncated or corrupt files, files without the
topics grading needs (named), recordings of an older session format, invalid rubrics. A corrupt
chunk in the middle costs its messages only; the report's ``warnings`` say so.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml
from rclpy.serialization import deserialize_message
from scipy.signal import butter, sosfiltfilt
from scipy.spatial import cKDTree
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msgs_util.convert import (NS_PER_S, point_cloud_arrays, pose_stamped_arrays, stamp_ns,
                               wrench_stamped_arrays)
from msgs_util.session.reading import (Problems, RecordingFileError, Summary, iter_messages,
                                       read_channels, read_summary, recorded_parameters,
                                       session_metadata, topic_channels)
from msgs_util.session.recording import MAX_CONTACT_GAP_S
from soft_tissue_sim import __version__
from soft_tissue_sim.errors import InputError, number_text_hint, yaml_problem
from soft_tissue_sim.resources import share_path

from .report import ReportData, render_html

#: Topics grading needs (matched by their last name component), and their types.
REQUIRED_TOPICS = {'physics_step': 'geometry_msgs/msg/WrenchStamped',
                   'tool_pose': 'geometry_msgs/msg/PoseStamped',
                   'particles': 'sensor_msgs/msg/PointCloud2',
                   'rest_particles': 'sensor_msgs/msg/PointCloud2',
                   'rest_surfaces': 'visualization_msgs/msg/MarkerArray'}
EVENTS_TOPIC = 'simulator_events'
#: Format tag of the JSON report.
REPORT_FORMAT = 'haptic_anatomy_grade 1'

#: s, tool poses further apart than this split the tool track (nothing is interpolated across)
TRACK_GAP_S = 0.1
#: Hz, uniform rate of the resampled tool track
RESAMPLE_HZ = 1000.0
#: Hz, cut-off of the zero-phase low-pass filter of the tool track
LOWPASS_HZ = 10.0
#: m/s, the tool moves while its filtered speed is above this
MOVEMENT_SPEED_M_S = 0.005
#: s, shorter runs above the movement speed are not movements
MIN_MOVEMENT_S = 0.2
#: Hz, rate of the speed profile SPARC is computed on (the track is low-passed at 10 Hz)
SPARC_HZ = 100.0
#: SPARC parameters of Balasubramanian et al. 2015: Hz, relative amplitude, zero-padding level
SPARC_CUTOFF_HZ, SPARC_AMPLITUDE, SPARC_PADLEVEL = 10.0, 0.05, 4
#: m, a surface vertex further than this from every rest particle is reported
VERTEX_TOLERANCE_M = 1e-5
#: s, the contact debounce of a rubric that sets none
DEFAULT_DEBOUNCE_S = 0.05
#: significant digits of the floats of the JSON report
DIGITS = 6


class SessionError(InputError):
    """A session file that cannot be graded (not a workstation session, older format, no data)."""


class RubricError(InputError):
    """A rubric file that is missing or invalid; the message names the file and the field."""


# --- rubric --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class OrganRule:
    """Rubric of one organ: safe force (N), longest time above it (s), least contact time (s);
    None where the rubric sets none."""
    safe_force_n: float | None = None
    max_time_above_safe_s: float | None = None
    min_contact_s: float | None = None


@dataclass(frozen=True)
class Rubric:
    """A validated rubric (:func:`load_rubric`; the schema is in ``config/rubric.yaml``)."""
    name: str
    sha256: str
    contact_debounce_s: float = DEFAULT_DEBOUNCE_S
    max_duration_s: float | None = None
    max_peak_force_n: float | None = None
    min_smoothness_sparc: float | None = None
    organs: dict[str, OrganRule] = field(default_factory=dict)


_RUBRIC_KEYS = ('name', 'contact_debounce_s', 'max_duration_s', 'max_peak_force_n',
                'min_smoothness_sparc', 'organs')
_ORGAN_KEYS = ('safe_force_n', 'max_time_above_safe_s', 'min_contact_s')


def default_rubric_path() -> Path:
    """The package's ``config/rubric.yaml`` (:func:`~soft_tissue_sim.resources.share_path`)."""
    return share_path('config', 'rubric.yaml')


def _number(path: Path, where: str, value: Any, *, low: float = -math.inf,
            high: float = math.inf, above: bool = False) -> float:
    """A finite number in [low, high] (in (low, high] if ``above``); RubricError otherwise."""
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(value) and (value > low if above else value >= low)
          and value <= high)
    if not ok:
        bounds = ([f'{">" if above else ">="} {low:g}'] if low > -math.inf else []) + (
            [f'<= {high:g}'] if high < math.inf else [])
        raise RubricError(f'{path}: {where}: must be a number {" and ".join(bounds)}, got '
                          f'{value!r}{number_text_hint(value)}')
    return float(value)


def _unknown(path: Path, where: str, keys, allowed: Sequence[str]) -> None:
    extra = sorted(str(k) for k in keys if k not in allowed)
    if extra:
        raise RubricError(f'{path}: {where}unknown field{"s" if len(extra) > 1 else ""} '
                          f'{", ".join(extra)} (known: {", ".join(allowed)})')


def load_rubric(path: str | os.PathLike) -> Rubric:
    """Read and validate a rubric YAML file; RubricError naming the file and field otherwise."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise RubricError(f'{path}: no such rubric file') from None
    except OSError as exc:
        raise RubricError(f'{path}: cannot read the rubric: {exc.strerror or exc}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RubricError(f'{path}: not valid YAML {yaml_problem(exc)}') from None
    if not isinstance(data, dict):
        raise RubricError(f'{path}: a rubric is a mapping of fields, got '
                          f'{"an empty file" if data is None else type(data).__name__}')
    _unknown(path, '', data, _RUBRIC_KEYS)
    name = data.get('name', path.stem)
    if not isinstance(name, str):
        raise RubricError(f'{path}: name: must be text, got {name!r}')

    def optional(key: str, **bounds) -> float | None:
        return None if data.get(key) is None else _number(path, key, data[key], **bounds)

    organs_data = data.get('organs') or {}
    if not isinstance(organs_data, dict):
        raise RubricError(f'{path}: organs: must map organ names to their rules, got '
                          f'{type(organs_data).__name__}')
    organs = {}
    for organ, rule in organs_data.items():
        where = f'organs.{organ}'
        if not isinstance(rule, dict):
            raise RubricError(f'{path}: {where}: must be a mapping of '
                              f'{", ".join(_ORGAN_KEYS)}, got {rule!r}')
        _unknown(path, f'{where}: ', rule, _ORGAN_KEYS)
        values = {key: None if rule.get(key) is None else
                  _number(path, f'{where}.{key}', rule[key], low=0.0, above=key == 'safe_force_n')
                  for key in _ORGAN_KEYS}
        if values['max_time_above_safe_s'] is not None and values['safe_force_n'] is None:
            raise RubricError(f'{path}: {where}.max_time_above_safe_s: needs '
                              f'{where}.safe_force_n')
        organs[str(organ)] = OrganRule(**values)
    debounce = optional('contact_debounce_s', low=0.0)
    return Rubric(name=name, sha256=hashlib.sha256(text).hexdigest(),
                  contact_debounce_s=DEFAULT_DEBOUNCE_S if debounce is None else debounce,
                  max_duration_s=optional('max_duration_s', low=0.0, above=True),
                  max_peak_force_n=optional('max_peak_force_n', low=0.0, above=True),
                  min_smoothness_sparc=optional('min_smoothness_sparc', high=0.0),
                  organs=organs)


# --- reading a session ---------------------------------------------------------------------------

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
    dt_s: the simulator's step; events: event name -> count; warnings: text.
    """
    path: Path
    summary: Summary
    metadata: dict[str, str]
    session_id: str
    dt_s: float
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
    safe = re.sub(r'[^A-Za-z0-9._-]', '_', meta.get('session_id') or path.stem).lstrip('.')
    return safe or 'session'


def _step_dt(summary: Summary, times: np.ndarray, warnings: list[str]) -> float:
    """The simulator's ``dt`` (s) from its parameters, else the median step interval."""
    try:
        dt = float(recorded_parameters(summary, 'simulator')['dt'])
    except (RecordingFileError, KeyError, ValueError, TypeError):
        dt = None
    if dt is not None and math.isfinite(dt) and dt > 0:
        return dt
    steps = np.diff(times)
    steps = steps[steps > 0]
    dt = float(np.median(steps)) / NS_PER_S if len(steps) else 1e-3
    warnings.append(f'no valid simulator parameter dt in the recording: a step is taken as '
                    f'{dt:g} s (the median interval)')
    return dt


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
    return Session(
        path=path, summary=summary, metadata=meta, session_id=_session_id(meta, path),
        dt_s=_step_dt(summary, step_times, warnings), step_times=step_times,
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


# --- metrics -------------------------------------------------------------------------------------

def nearest(times: np.ndarray, query: np.ndarray | float) -> np.ndarray:
    """Index into ``times`` ((n,) ascending, n >= 1) of the time nearest each ``query`` (the
    earlier one on a tie); the shape of ``query``."""
    after = np.clip(np.searchsorted(times, query), 0, len(times) - 1)
    before = np.maximum(after - 1, 0)
    return np.where(np.abs(times[before] - query) <= np.abs(times[after] - query), before, after)


def step_durations(t: np.ndarray, dt: float) -> np.ndarray:
    """(n,) s each step lasts: to the next step, at most MAX_CONTACT_GAP_S; the last: dt.
    t : (n,) sorted step times, s."""
    if not len(t):
        return np.zeros(0)
    return np.append(np.minimum(np.diff(t), MAX_CONTACT_GAP_S), dt)


def runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) indices (both inclusive) of the runs of True in ``flags`` (n,) bool."""
    edges = np.diff(np.concatenate([[False], flags, [False]]).astype(np.int8))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1


def contact_runs(flags: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) indices (both inclusive) of the runs of True in ``flags`` (n,) bool, also
    split where no step came for more than MAX_CONTACT_GAP_S (a pause or a gap in the
    recording). t : (n,) sorted step times, s."""
    after_gap = np.concatenate([[True], np.diff(t) > MAX_CONTACT_GAP_S])
    before = np.concatenate([[False], flags[:-1]])
    after = np.concatenate([flags[1:], [False]])
    return (np.flatnonzero(flags & (~before | after_gap)),
            np.flatnonzero(flags & (~after | np.append(after_gap[1:], True))))


def episodes(flags: np.ndarray, t: np.ndarray, w: np.ndarray,
             debounce: float) -> list[tuple[float, float]]:
    """Contacts: (start, end) s of the :func:`contact_runs` of ``flags``, runs less than
    ``debounce`` s apart merged, but for one that starts after a gap (the step before the gap
    lasts MAX_CONTACT_GAP_S, so what is left of the gap may be shorter than the debounce).
    t : (n,) step times, s; w : (n,) step durations, s."""
    first, last = contact_runs(flags, t)
    merged: list[tuple[float, float]] = []
    for a, b in zip(first.tolist(), last.tolist()):
        start, end = float(t[a]), float(t[b] + w[b])
        if (merged and start - merged[-1][1] < debounce
                and t[a] - t[a - 1] <= MAX_CONTACT_GAP_S):
            merged[-1] = (merged[-1][0], end)
        else:
            merged.append((start, end))
    return merged


def attribute_steps(t: np.ndarray, in_contact: np.ndarray, frame_t: np.ndarray,
                    frame_organs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The organs each step in contact is attributed to, by the rule of the module docstring.

    t : (n,) sorted step times, s; in_contact : (n,) bool
    frame_t : (f,) sorted particle frame times, s; frame_organs : (f, k) bool
    Returns organs (n, k) bool and the indices (u,) of the steps in contact that no frame of
    their run resolves (their row is all False; the caller attributes them otherwise).
    """
    n = len(t)
    out = np.zeros((n, frame_organs.shape[1]), bool)
    steps = np.flatnonzero(in_contact)
    shown = np.flatnonzero(frame_organs.any(axis=1))
    if not len(steps) or not len(shown):
        return out, steps
    first, last = contact_runs(in_contact, t)
    run_of = np.full(n, -1)
    for r, (a, b) in enumerate(zip(first.tolist(), last.tolist())):
        run_of[a:b + 1] = r
    # the run of each frame that shows contact: that of the step nearest to it in time, none for
    # a frame in a gap (farther than MAX_CONTACT_GAP_S from every step)
    ft = frame_t[shown]
    near = nearest(t, ft)
    frame_run = np.where(np.abs(t[near] - ft) <= MAX_CONTACT_GAP_S, run_of[near], -1)
    # for each step: the frames just before and after it, if they are of its run
    right = np.searchsorted(ft, t[steps])
    left = np.maximum(right - 1, 0)
    right = np.minimum(right, len(ft) - 1)
    step_run = run_of[steps]
    d_left = np.where((frame_run[left] == step_run) & (ft[left] <= t[steps]),
                      t[steps] - ft[left], np.inf)
    d_right = np.where((frame_run[right] == step_run) & (ft[right] >= t[steps]),
                       ft[right] - t[steps], np.inf)
    chosen = np.where(d_left <= d_right, left, right)
    resolved = np.isfinite(np.minimum(d_left, d_right))
    out[steps[resolved]] = frame_organs[shown[chosen[resolved]]]
    return out, steps[~resolved]


def sparc(speed: np.ndarray, fs: float, cutoff: float = SPARC_CUTOFF_HZ,
          amplitude: float = SPARC_AMPLITUDE, padlevel: int = SPARC_PADLEVEL) -> float:
    """SPARC of one movement (Balasubramanian et al. 2015): minus the arc length of its
    normalised magnitude spectrum, up to the last frequency below ``cutoff`` (Hz) where the
    magnitude is at least ``amplitude``, with frequency normalised by that band.

    speed : (n,) m/s at ``fs`` Hz. Returns a value <= 0 (0: a constant; about -1.4: minimum jerk).
    """
    nfft = 2 ** (int(math.ceil(math.log2(max(len(speed), 1)))) + padlevel)
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    magnitude = np.abs(np.fft.rfft(speed, nfft))
    if magnitude.max() == 0:
        return 0.0
    band = f <= cutoff
    f, magnitude = f[band], magnitude[band] / magnitude.max()
    above = np.flatnonzero(magnitude >= amplitude)
    f, magnitude = f[above[0]:above[-1] + 1], magnitude[above[0]:above[-1] + 1]
    if len(f) < 2:
        return 0.0
    return -float(np.sum(np.hypot(np.diff(f) / (f[-1] - f[0]), np.diff(magnitude))))


@dataclass
class ToolTrack:
    """The filtered tool track: pieces of (times (n,) s, positions (n, 3) m, speeds (n,) m/s)
    at RESAMPLE_HZ, and the path metrics."""
    pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    path_length_m: float
    tracked_s: float
    max_speed_m_s: float
    smoothness_sparc: float | None
    movements: int


def movements(speed: np.ndarray) -> list[tuple[int, int]]:
    """The movements of a speed profile (n,) m/s at RESAMPLE_HZ: (first, last) sample indices,
    both inclusive. A movement is found as a run above MOVEMENT_SPEED_M_S lasting at least
    MIN_MOVEMENT_S, and reaches out on both sides for as long as the speed keeps falling: to
    rest, or to the slowest point between two movements. (Cut at the threshold, a small or slow
    movement would lose the flanks of its speed profile, a large part of it, and score as less
    smooth than the same movement made larger: a minimum-jerk reach of 5 mm scored -1.93 against
    -1.41 for 5 cm.)"""
    found = []
    first, last = runs(speed > MOVEMENT_SPEED_M_S)
    for i, j in zip(first.tolist(), last.tolist()):
        if (j - i + 1) / RESAMPLE_HZ < MIN_MOVEMENT_S:
            continue
        while i > 0 and speed[i - 1] < speed[i]:
            i -= 1
        while j < len(speed) - 1 and speed[j + 1] < speed[j]:
            j += 1
        found.append((i, j))
    return found


def tool_track(t: np.ndarray, positions: np.ndarray) -> ToolTrack:
    """Path length, speeds and smoothness of a tool track (the rules of the module docstring).

    t : (m,) sorted distinct pose times, s; positions : (m, 3) m, scene frame
    """
    sos = butter(4, LOWPASS_HZ, fs=RESAMPLE_HZ, output='sos')
    step = int(round(RESAMPLE_HZ / SPARC_HZ))
    pieces, length, tracked, fastest = [], 0.0, 0.0, 0.0
    scores, weights = [], []
    breaks = np.flatnonzero(np.diff(t) > TRACK_GAP_S) + 1
    for a, b in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(t)]])):
        ts, ps = t[a:b], positions[a:b]
        if len(ts) < 2:
            continue
        samples = int(math.floor((ts[-1] - ts[0]) * RESAMPLE_HZ + 1e-9)) + 1
        grid = ts[0] + np.arange(samples) / RESAMPLE_HZ
        if samples < 2:
            continue
        track = np.stack([np.interp(grid, ts, ps[:, i]) for i in range(3)], axis=1)
        track = sosfiltfilt(sos, track, axis=0,
                            padlen=min(len(grid) - 1, int(RESAMPLE_HZ // 2)))
        speed = np.linalg.norm(np.gradient(track, 1.0 / RESAMPLE_HZ, axis=0), axis=1)
        pieces.append((grid, track, speed))
        length += float(np.linalg.norm(np.diff(track, axis=0), axis=1).sum())
        tracked += float(grid[-1] - grid[0])
        fastest = max(fastest, float(speed.max()))
        for i, j in movements(speed):
            scores.append(sparc(speed[i:j + 1:step], RESAMPLE_HZ / step))
            weights.append((j - i + 1) / RESAMPLE_HZ)
    smoothness = float(np.average(scores, weights=weights)) if scores else None
    return ToolTrack(pieces, length, tracked, fastest, smoothness, len(scores))


# --- grading -------------------------------------------------------------------------------------

def _rounded(value: Any) -> Any:
    """``value`` with every float to DIGITS significant digits (non-finite: None)."""
    if isinstance(value, float):
        return float(f'{value:.{DIGITS}g}') if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value


def _weighted(values: np.ndarray, w: np.ndarray) -> tuple[float | None, float | None]:
    """(mean, RMS) of values weighted by w; None without weight."""
    total = float(w.sum())
    if total <= 0:
        return None, None
    return float((w * values).sum() / total), math.sqrt(float((w * values ** 2).sum() / total))


def _item(item: str, value: float | None, limit: float, at_most: bool, text: str,
          organ: str | None = None) -> dict[str, Any]:
    """One rubric item, judged on the value as the report gives it (rounded: a sum of 300 steps
    of 1 ms is 0.30000000000000004 s, and must pass a limit of 0.3 s)."""
    value = _rounded(value)
    passed = None if value is None else bool(value <= limit if at_most else value >= limit)
    entry = {'item': item} if organ is None else {'item': item, 'organ': organ}
    entry.update({'value': value, 'limit': limit, 'comparison': '<=' if at_most else '>=',
                  'passed': passed, 'text': text})
    return entry


def _items(rubric: Rubric, duration: float, peak: float, smoothness: float | None,
           organs: dict[str, dict[str, Any]], warnings: list[str]) -> list[dict[str, Any]]:
    items = []
    if rubric.max_duration_s is not None:
        items.append(_item('duration', duration, rubric.max_duration_s, True,
                           f'session at most {rubric.max_duration_s:g} s'))
    if rubric.max_peak_force_n is not None:
        items.append(_item('peak_force', peak, rubric.max_peak_force_n, True,
                           f'peak force at most {rubric.max_peak_force_n:g} N'))
    if rubric.min_smoothness_sparc is not None:
        items.append(_item('smoothness', smoothness, rubric.min_smoothness_sparc, False,
                           f'smoothness (SPARC) at least {rubric.min_smoothness_sparc:g}'))
        if smoothness is None:
            warnings.append('smoothness not evaluated: the tool made no movement')
    for organ, rule in rubric.organs.items():
        metrics = organs.get(organ)
        if metrics is None:
            warnings.append(f'the rubric names organ {organ}, which is not in this session')
        if rule.max_time_above_safe_s is not None:
            items.append(_item(
                'time_above_safe_force', metrics['time_above_safe_s'] if metrics else 0.0,
                rule.max_time_above_safe_s, True,
                f'{organ}: at most {rule.max_time_above_safe_s:g} s above '
                f'{rule.safe_force_n:g} N', organ))
        if rule.min_contact_s is not None:
            items.append(_item('contact_time', metrics['contact_time_s'] if metrics else 0.0,
                               rule.min_contact_s, False,
                               f'{organ}: at least {rule.min_contact_s:g} s in contact', organ))
    return items


@dataclass
class Graded:
    """A graded session: the JSON report (a dict) and what the HTML report draws."""
    report: dict[str, Any]
    data: ReportData


def grade(path: str | os.PathLike, rubric: Rubric) -> Graded:
    """Grade one session file against a rubric (the module docstring defines every metric)."""
    session = read_session(path)
    warnings = list(session.warnings)
    t0 = session.step_times[0]
    t = (session.step_times - t0) / NS_PER_S
    w = step_durations(t, session.dt_s)
    magnitude = np.linalg.norm(session.step_forces, axis=1)
    in_contact = (session.step_forces != 0).any(axis=1)
    tool_t = (session.tool_times - t0) / NS_PER_S
    frame_t = (session.frame_times - t0) / NS_PER_S

    step_organs, unresolved = attribute_steps(t, in_contact, frame_t, session.frame_organs)
    if len(unresolved):  # touches no particle frame saw: the organ nearest to the tool
        pose = nearest(tool_t, t[unresolved])
        _, particle = cKDTree(session.rest_positions).query(session.tool_positions[pose])
        step_organs[unresolved, session.rest_organs[particle]] = True

    duration = float(t[-1] - t[0] + w[-1])
    peak_index = int(np.argmax(magnitude))
    peak = float(magnitude[peak_index])
    mean, rms = _weighted(magnitude, w)
    contact_mean, contact_rms = _weighted(magnitude[in_contact], w[in_contact])
    debounce = rubric.contact_debounce_s
    contacts = episodes(in_contact, t, w, debounce)
    indentation = session.frame_indentation.max(axis=0)
    organs, intervals, thresholds = {}, {}, {}
    for o, name in enumerate(session.organ_names):
        held = step_organs[:, o]
        rule = rubric.organs.get(name)
        safe = rule.safe_force_n if rule else None
        if safe is None:
            warnings.append(f'the rubric sets no safe force for {name}')
        else:
            thresholds[name] = safe
        intervals[name] = episodes(held, t, w, debounce)
        organs[name] = {
            'contact_time_s': float(w[held].sum()), 'contacts': len(intervals[name]),
            'safe_force_n': safe,
            'time_above_safe_s': None if safe is None else float(w[held & (magnitude > safe)]
                                                                 .sum()),
            'max_indentation_m': float(indentation[o])}
    track = tool_track(tool_t, session.tool_positions)
    items = _items(rubric, duration, peak, track.smoothness_sparc, organs, warnings)
    evaluated = [i['passed'] for i in items if i['passed'] is not None]
    meta = session.metadata
    report = {
        'format': REPORT_FORMAT,
        'session_id': session.session_id,
        'source': {'file': session.path.name, 'bytes': session.path.stat().st_size},
        'session': {key: meta.get(key, '') for key in (
            'session_format', 'software_version', 'model_hash', 'scene_attachment',
            'scene_sha256', 'started_at_ns')},
        'grader_version': __version__,
        'rubric': {'name': rubric.name, 'sha256': rubric.sha256},
        'passed': all(evaluated),
        'items_passed': sum(evaluated), 'items_evaluated': len(evaluated),
        'duration_s': duration,
        'physics_steps': len(t), 'particle_frames': len(frame_t), 'dt_s': session.dt_s,
        'force': {'peak_n': peak, 'peak_time_s': float(t[peak_index]), 'mean_n': mean,
                  'rms_n': rms, 'contact_mean_n': contact_mean, 'contact_rms_n': contact_rms},
        'contact': {'time_s': float(w[in_contact].sum()), 'contacts': len(contacts)},
        'organs': organs,
        'tool': {'frame_ids': list(session.tool_frames), 'path_length_m': track.path_length_m,
                 'tracked_s': track.tracked_s,
                 'mean_speed_m_s': (track.path_length_m / track.tracked_s
                                    if track.tracked_s > 0 else None),
                 'max_speed_m_s': track.max_speed_m_s,
                 'smoothness_sparc': track.smoothness_sparc, 'movements': track.movements},
        'events': session.events,
        'items': items,
        'warnings': warnings,
    }
    report = _rounded(report)

    peak_frame = int(nearest(frame_t, t[peak_index]))
    positions = frame_positions(session, peak_frame)
    if positions is None:
        positions = session.rest_positions
        report['warnings'].append('the particle frame of the peak force cannot be read again; '
                                  'the picture shows the organs at rest')
    tool_at_peak = session.tool_positions[nearest(tool_t, t[peak_index])]
    data = ReportData(
        time_s=t, force_n=magnitude, safe_force_n=thresholds,
        organ_names=session.organ_names, organ_colors=session.organ_colors,
        contact_intervals=intervals,
        tool_path=[(piece_t, piece_p) for piece_t, piece_p, _ in track.pieces],
        rest_positions=session.rest_positions, rest_organs=session.rest_organs,
        peak_time_s=float(t[peak_index]), peak_frame_time_s=float(frame_t[peak_frame]),
        peak_surfaces=[positions[tri] for tri in session.surfaces],
        peak_tool_position=tool_at_peak)
    return Graded(report, data)


def grade_session(path: str | os.PathLike, rubric: Rubric | str | os.PathLike | None = None
                  ) -> dict[str, Any]:
    """The JSON report (a dict) of one session file; ``rubric``: a Rubric, a rubric file, or
    None for the default rubric. Raises InputError subclasses for bad input."""
    if not isinstance(rubric, Rubric):
        rubric = load_rubric(default_rubric_path() if rubric is None else rubric)
    return grade(path, rubric).report


def report_json(report: dict[str, Any]) -> str:
    """The report as JSON text (deterministic)."""
    return json.dumps(report, indent=2, allow_nan=False) + '\n'


def _csv_row(report: dict[str, Any]) -> dict[str, Any]:
    row = {'session_id': report['session_id'], 'file': report['source']['file'],
           'passed': report['passed'], 'items_passed': report['items_passed'],
           'items_evaluated': report['items_evaluated'], 'duration_s': report['duration_s'],
           'peak_force_n': report['force']['peak_n'], 'mean_force_n': report['force']['mean_n'],
           'rms_force_n': report['force']['rms_n'], 'contact_time_s': report['contact']['time_s'],
           'contacts': report['contact']['contacts'],
           'path_length_m': report['tool']['path_length_m'],
           'mean_speed_m_s': report['tool']['mean_speed_m_s'],
           'max_speed_m_s': report['tool']['max_speed_m_s'],
           'smoothness_sparc': report['tool']['smoothness_sparc']}
    for organ, metrics in report['organs'].items():
        for key in ('contact_time_s', 'contacts', 'time_above_safe_s', 'max_indentation_m'):
            row[f'{organ}_{key}'] = metrics[key]
    return row


def sessions_csv(reports: Sequence[dict[str, Any]]) -> str:
    """CSV text, one row per report; organ columns are the union over the sessions."""
    rows = [_csv_row(r) for r in reports]
    columns = list(dict.fromkeys(key for row in rows for key in row))
    out = io.StringIO()
    writer = csv.DictWriter(out, columns, lineterminator='\n')
    writer.writeheader()
    writer.writerows({k: '' if v is None else v for k, v in row.items()} for row in rows)
    return out.getvalue()


# --- command line --------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('files', nargs='+', metavar='FILE', help='session files (MCAP)')
    parser.add_argument('--rubric', default=None, metavar='RUBRIC.yaml',
                        help=f'rubric (default: {default_rubric_path()})')
    parser.add_argument('--out', default='.', metavar='DIR',
                        help='directory for <session_id>.json and .html (and sessions.csv for '
                             'several files; default: the current directory)')


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding='utf-8')
    except OSError as exc:
        raise InputError(f'{path}: cannot write: {exc.strerror or exc}') from None


def write_reports(graded: Graded, out: Path) -> tuple[Path, Path]:
    """Write ``<out>/<session_id>.json`` and ``.html`` of a graded session; returns their paths."""
    session_id = graded.report['session_id']
    json_path, html_path = out / f'{session_id}.json', out / f'{session_id}.html'
    _write(json_path, report_json(graded.report))
    _write(html_path, render_html(graded.report, graded.data))
    return json_path, html_path


def run(args: argparse.Namespace) -> int:
    rubric = load_rubric(default_rubric_path() if args.rubric is None else args.rubric)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f'{out}: cannot create the output directory: '
                         f'{exc.strerror or exc}') from None
    files = list(dict.fromkeys(Path(f) for f in args.files))
    reports, failures, written = [], [], {}
    for path in files:
        try:
            graded = grade(path, rubric)
        except InputError as exc:
            failures.append(str(exc))
            continue
        report = graded.report
        session_id = report['session_id']
        if session_id in written:
            failures.append(f'{path}: holds session {session_id}, as {written[session_id]} '
                            'does: not graded twice')
            continue
        written[session_id] = path
        json_path, html_path = write_reports(graded, out)
        reports.append(report)
        print(f'{path}: {"passed" if report["passed"] else "failed"} '
              f'({report["items_passed"]}/{report["items_evaluated"]} rubric items); report '
              f'{html_path}, data {json_path}'
              + (f'; {len(report["warnings"])} warnings' if report['warnings'] else ''))
    if len(files) > 1 and reports:
        csv_path = out / 'sessions.csv'
        _write(csv_path, sessions_csv(reports))
        print(f'{len(reports)} sessions: {csv_path}')
    if failures:
        raise InputError('\n'.join(failures))
    return 0
