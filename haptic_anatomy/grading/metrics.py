"""Metrics of a graded session, numpy-first: step durations and rate, contact runs and their organs,
weighted force statistics, the filtered tool track (path length, speeds) and its smoothness
(SPARC: Balasubramanian et al., J NeuroEng Rehabil 12:112, 2015).

Times in s from the first physics step, positions in m (scene frame), speeds in m/s, forces in
N. The definitions are in ``docs/grading.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfiltfilt

from msgs_util.session.layout import MAX_CONTACT_GAP_S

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


def step_rate(t: np.ndarray) -> float | None:
    """Hz, the physics steps per second reached: the reciprocal of the mean interval between
    consecutive steps, each at most MAX_CONTACT_GAP_S (a pause is not slow physics); None
    without an interval. t : (n,) sorted step times, s."""
    total = float(np.minimum(np.diff(t), MAX_CONTACT_GAP_S).sum()) if len(t) > 1 else 0.0
    return (len(t) - 1) / total if total > 0 else None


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
    """The organs each step in contact is attributed to: those of the particle frame nearest to
    it within its own contact run (``docs/grading.md``).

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
    rest, or to the slowest point between two movements (why: ``docs/grading.md``)."""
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
    """Path length, speeds and smoothness of a tool track (``docs/grading.md``).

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



def weighted(values: np.ndarray, w: np.ndarray) -> tuple[float | None, float | None]:
    """(mean, RMS) of values weighted by w; None without weight."""
    total = float(w.sum())
    if total <= 0:
        return None, None
    return float((w * values).sum() / total), math.sqrt(float((w * values ** 2).sum() / total))
