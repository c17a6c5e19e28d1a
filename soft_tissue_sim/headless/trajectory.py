"""Tool trajectories: the TRAJ.csv files that ``haptic-anatomy simulate`` (and the virtual device)
drive the tool along.

Format: a header line naming the columns, then one row per sample, comma-separated::

    t,x,y,z,qx,qy,qz,qw
    0.0,0.0,0.0,0.05,0,0,0,1
    0.5,0.0,0.0,0.04,0,0,0,1

``t`` in seconds, strictly increasing; ``x, y, z`` the tool's reference point in the scene frame,
in metres (or millimetres with ``units='mm'``); ``qx, qy, qz, qw`` optional, the tool orientation
as a quaternion (normalised on reading; identity when the columns are absent). Columns may come in
any order; blank lines and lines starting with ``#`` are skipped. A file that breaks any of these
rules is refused with a :class:`TrajectoryError` naming the file and the line.

Between rows the pose is interpolated: linearly in position, by slerp in orientation; before the
first row and after the last the pose is held.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.pose import Pose
from soft_tissue_sim.units import UNITS

REQUIRED = ('t', 'x', 'y', 'z')
QUATERNION = ('qx', 'qy', 'qz', 'qw')


class TrajectoryError(InputError):
    """A trajectory file that cannot be used; the message names the file and the line."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Tool poses over time (scene frame).

    times : (k,) float, s, strictly increasing
    positions : (k, 3) float, m
    orientations : (k, 4) float, unit quaternions x, y, z, w
    """

    times: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray

    @property
    def start(self) -> float:
        return float(self.times[0])

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def pose(self, t: float) -> Pose:
        """The tool pose at time ``t`` (s): interpolated between rows, held outside them."""
        times = self.times
        if t <= times[0]:
            return Pose(self.positions[0], self.orientations[0])
        if t >= times[-1]:
            return Pose(self.positions[-1], self.orientations[-1])
        k = int(np.searchsorted(times, t, side='right')) - 1
        s = (t - times[k]) / (times[k + 1] - times[k])
        return Pose(self.positions[k], self.orientations[k]).interpolate(
            Pose(self.positions[k + 1], self.orientations[k + 1]), s)


def read_trajectory(path: str | os.PathLike, units: str = 'm') -> Trajectory:
    """Read a TRAJ.csv file (see the module docstring).

    units : 'm' or 'mm', the unit of the x, y, z columns
    """
    path = Path(path)
    if units not in UNITS:
        raise TrajectoryError(f'{path}: trajectory units must be one of {sorted(UNITS)}, '
                              f'got {units!r}')
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f'{path}: cannot read the trajectory ({exc})') from exc
    rows = [(number, line) for number, line in enumerate(lines, start=1)
            if line.strip() and not line.lstrip().startswith('#')]
    if not rows:
        raise TrajectoryError(f'{path}: empty trajectory, expected a header line '
                              f'"{",".join(REQUIRED)}[,{",".join(QUATERNION)}]"')
    header_line, header = rows[0]
    columns = [name.strip() for name in header.split(',')]
    allowed = REQUIRED + QUATERNION
    for name in columns:
        if name not in allowed:
            raise TrajectoryError(f'{path}: line {header_line}: unknown column {name!r} in the '
                                  f'header (columns are {", ".join(allowed)})')
    duplicates = sorted({name for name in columns if columns.count(name) > 1})
    if duplicates:
        raise TrajectoryError(f'{path}: line {header_line}: column {duplicates[0]!r} appears '
                              'twice in the header')
    missing = [name for name in REQUIRED if name not in columns]
    if missing:
        raise TrajectoryError(f'{path}: line {header_line}: missing column '
                              f'{", ".join(missing)} (the header needs {", ".join(REQUIRED)})')
    has_quaternion = any(name in columns for name in QUATERNION)
    if has_quaternion and not all(name in columns for name in QUATERNION):
        absent = [name for name in QUATERNION if name not in columns]
        raise TrajectoryError(f'{path}: line {header_line}: missing column {", ".join(absent)} '
                              f'(an orientation needs all of {", ".join(QUATERNION)})')
    if len(rows) == 1:
        raise TrajectoryError(f'{path}: no data rows after the header (line {header_line})')

    values = np.empty((len(rows) - 1, len(columns)))
    for r, (number, line) in enumerate(rows[1:]):
        fields = line.split(',')
        if len(fields) != len(columns):
            raise TrajectoryError(f'{path}: line {number}: {len(fields)} values, the header has '
                                  f'{len(columns)} columns')
        for c, (name, text) in enumerate(zip(columns, fields)):
            try:
                value = float(text)
            except ValueError:
                raise TrajectoryError(f'{path}: line {number}: column {name}: {text.strip()!r} '
                                      'is not a number') from None
            if not math.isfinite(value):
                raise TrajectoryError(f'{path}: line {number}: column {name}: {text.strip()!r} '
                                      'is not a finite number')
            values[r, c] = value
    index = {name: c for c, name in enumerate(columns)}
    times = values[:, index['t']]
    for r in range(1, len(times)):
        if not times[r] > times[r - 1]:
            raise TrajectoryError(
                f'{path}: line {rows[r + 1][0]}: time {float(times[r])!r} s is not after the '
                f'previous row\'s {float(times[r - 1])!r} s (line {rows[r][0]}); rows must be '
                'sorted by strictly increasing time')
    positions = values[:, [index[name] for name in ('x', 'y', 'z')]] * UNITS[units]
    if has_quaternion:
        orientations = values[:, [index[name] for name in QUATERNION]]
        norms = np.linalg.norm(orientations, axis=1)
        bad = np.flatnonzero(norms < 1e-9)
        if len(bad):
            raise TrajectoryError(f'{path}: line {rows[bad[0] + 1][0]}: the quaternion '
                                  'qx, qy, qz, qw is zero')
        orientations = orientations / norms[:, None]
    else:
        orientations = np.tile([0.0, 0.0, 0.0, 1.0], (len(times), 1))
    return Trajectory(np.ascontiguousarray(times), np.ascontiguousarray(positions),
                      np.ascontiguousarray(orientations))
