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

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from msgs_util.convert import NS_PER_S
from soft_tissue_sim import __version__

from .metrics import attribute_steps, episodes, nearest, step_durations, tool_track, weighted
from .output import rounded
from .report import ReportData
from .rubric import Rubric, default_rubric_path, load_rubric, rubric_items
from .session import frame_positions, read_session

#: Format tag of the JSON report.
REPORT_FORMAT = 'haptic_anatomy_grade 1'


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
    mean, rms = weighted(magnitude, w)
    contact_mean, contact_rms = weighted(magnitude[in_contact], w[in_contact])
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
    items = rubric_items(rubric, duration, peak, track.smoothness_sparc, organs, warnings)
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
    report = rounded(report)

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
