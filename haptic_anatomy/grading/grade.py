"""Grading of a recorded session: :func:`grade` reads a session file (:mod:`.session`),
computes its metrics (:mod:`.metrics`), judges the rubric's items (:mod:`.rubric`) and gives the
JSON report (a dict, which :mod:`.output` writes) with what the HTML report draws
(:mod:`.report`); :func:`grade_session` gives the report alone. The command is :mod:`.command`.

Units are SI (forces in N, positions in m, times in s from the first physics step, by receive
time). The definitions of the metrics (steps, contacts and their organs, forces, indentation,
the tool path and its smoothness, SPARC: Balasubramanian et al., J NeuroEng Rehabil 12:112,
2015) and the handling of bad input are in ``docs/grading.md``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from msgs_util.convert import NS_PER_S
from soft_tissue_sim import __version__

from .metrics import (attribute_steps, episodes, nearest, step_durations, step_rate, tool_track,
                      weighted)
from .output import rounded
from .report import ReportData
from .rubric import Rubric, default_rubric_path, evaluated, load_rubric, rubric_items
from .session import frame_positions, read_session

#: Format tag of the JSON report.
REPORT_FORMAT = 'haptic_anatomy_grade 1'
#: A session whose physics reached less than this fraction of the simulator's physics_rate is
#: warned about (what it means for the student: ``docs/grading.md``, "Physics rate").
RATE_WARNING_FRACTION = 0.9


@dataclass
class Graded:
    """A graded session: the JSON report (a dict) and what the HTML report draws."""
    report: dict[str, Any]
    data: ReportData


def grade(path: str | os.PathLike, rubric: Rubric) -> Graded:
    """Grade one session file against a rubric (``docs/grading.md`` defines every metric)."""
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
    rate, target = step_rate(t), session.physics_rate_hz
    factor = None if rate is None else rate * session.dt_s
    if rate is not None and target is not None and rate < RATE_WARNING_FRACTION * target:
        warnings.append(f'the physics reached {rate:.0f} of its {target:g} Hz (real-time factor '
                        f'{factor:.2f}), below {RATE_WARNING_FRACTION:g} of its rate: the force '
                        'between physics steps came from the linear contact model and the '
                        'tissue ran slower than real time')
    track = tool_track(tool_t, session.tool_positions)
    items = rubric_items(rubric, duration, peak, track.smoothness_sparc, organs, warnings)
    verdicts = evaluated(items)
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
        'passed': all(verdicts),
        'items_passed': sum(verdicts), 'items_evaluated': len(verdicts),
        'duration_s': duration,
        'physics_steps': len(t), 'particle_frames': len(frame_t), 'dt_s': session.dt_s,
        'physics_rate_hz': rate, 'physics_target_hz': target, 'real_time_factor': factor,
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
