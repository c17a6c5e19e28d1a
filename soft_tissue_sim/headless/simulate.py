"""``haptic-anatomy simulate``: drive the tool along a trajectory with no ROS graph.

    haptic-anatomy simulate SCENE.yaml --trajectory TRAJ.csv --out RESULT.csv
        [--integrator NAME] [--trajectory-units mm] [--tool JSON] [--dt S]

Builds (or loads from the cache) the scene's model, steps the engine as fast as the machine
allows from the trajectory's first time to its last, one physics step every dt with the tool at
the trajectory's interpolated pose, and prints the real-time factor (simulated time / wall time
of the stepping loop). RESULT.csv has one row per physics step: ``t`` (s, trajectory time),
``x, y, z`` (tool reference point, m, scene frame), ``fx, fy, fz`` (the feedback force on the
user's hand, N, scene frame) and ``contacts`` (number of contact particles). A trajectory that
never comes within the organs' size of them is warned about on stderr (positions in millimetres
read as metres run metres away and feel nothing).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from soft_tissue_sim.errors import InputError, yaml_problem
from soft_tissue_sim.geometry.tools import DEFAULT_TOOL_RADIUS, tool_from_config
from soft_tissue_sim.physics.engine import DT_RANGE, Engine
from soft_tissue_sim.physics.integrators import DEFAULT_INTEGRATOR, INTEGRATORS
from soft_tissue_sim.units import UNITS

from .trajectory import read_trajectory

DEFAULT_TOOL = {'shape': 'sphere', 'radius': DEFAULT_TOOL_RADIUS}
#: the most physics steps one run takes (an hour at 1 kHz; the result is held in memory)
MAX_STEPS = 3_600_000
COLUMNS = ('t', 'x', 'y', 'z', 'fx', 'fy', 'fz', 'contacts')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('scene', type=Path, metavar='SCENE.yaml', help='scene description')
    parser.add_argument('--trajectory', type=Path, required=True, metavar='TRAJ.csv',
                        help='tool trajectory: header t,x,y,z[,qx,qy,qz,qw], seconds and metres')
    parser.add_argument('--out', type=Path, required=True, metavar='RESULT.csv',
                        help='where to write t,x,y,z,fx,fy,fz,contacts, one row per step')
    parser.add_argument('--integrator', choices=sorted(INTEGRATORS), default=DEFAULT_INTEGRATOR,
                        help=f'time integrator (default {DEFAULT_INTEGRATOR})')
    parser.add_argument('--trajectory-units', choices=sorted(UNITS), default='m',
                        help='unit of the trajectory positions (default m)')
    parser.add_argument('--tool', default=json.dumps(DEFAULT_TOOL), metavar='JSON',
                        help='tool shape as a JSON/YAML mapping '
                             f'(default {json.dumps(DEFAULT_TOOL)})')
    parser.add_argument('--dt', type=float, default=1e-3, metavar='S',
                        help=f'physics time step, s, from {DT_RANGE[0]:g} to {DT_RANGE[1]:g} '
                             '(default 0.001)')


def warn_if_far(path: np.ndarray, particles: np.ndarray, units: str) -> None:
    """Say on stderr when the trajectory's positions (k, 3) m never come within the organs'
    size of their bounding box (particles (n, 3) m): likely positions in another unit."""
    low, high = particles.min(axis=0), particles.max(axis=0)
    size = float(np.max(high - low))
    gap = float(np.min(np.linalg.norm(np.maximum(0.0, np.maximum(low - path, path - high)),
                                      axis=1)))
    if gap > size:
        other = ' or '.join(f'--trajectory-units {u}' for u in sorted(UNITS) if u != units)
        print(f'haptic-anatomy simulate: warning: the trajectory never comes nearer than '
              f'{gap:.3g} m to the organs (which span {size:.3g} m): are its positions in '
              f'{units}? ({other} reads them in another unit)', file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from soft_tissue_sim.building.builder import model_for_scene

    if not DT_RANGE[0] <= args.dt <= DT_RANGE[1]:
        raise InputError(f'--dt must be from {DT_RANGE[0]:g} to {DT_RANGE[1]:g} s (the '
                         f'simulator node\'s range), got {args.dt:g}')
    trajectory = read_trajectory(args.trajectory, args.trajectory_units)
    try:
        tool_config = yaml.safe_load(args.tool)
    except yaml.YAMLError as exc:
        raise InputError(f'--tool: not a JSON/YAML mapping ({yaml_problem(exc)})') from exc
    tool = tool_from_config(tool_config, where='--tool')
    model = model_for_scene(args.scene)
    warn_if_far(trajectory.positions, model.rest_positions, args.trajectory_units)
    engine = Engine(model, tool, args.integrator, args.dt)

    steps = int(np.floor((trajectory.end - trajectory.start) / engine.dt + 1e-9)) + 1
    if steps > MAX_STEPS:
        raise InputError(f'{args.trajectory}: {trajectory.end - trajectory.start:g} s at dt = '
                         f'{engine.dt:g} s is {steps} steps, more than {MAX_STEPS} (are its '
                         'times in seconds?)')
    rows = np.zeros((steps, len(COLUMNS)))
    start = time.perf_counter()
    for k in range(steps):
        t = trajectory.start + k * engine.dt
        pose = trajectory.pose(t)
        result = engine.step(pose)
        if engine.diverged:
            raise InputError(f'the simulation diverged at t = {t:.4f} s (the tissue beyond 1 km '
                             f'or non-finite): the {args.integrator} integrator is unstable at '
                             f'dt = {engine.dt:g} s for this scene; use a smaller --dt or the '
                             'implicit integrator')
        row = rows[k]
        row[0] = t
        row[1:4] = pose.position
        row[4:7] = engine.contact_model().force      # as rendered to the hand (engine doc)
        row[7] = len(result.contacts)
    wall = time.perf_counter() - start
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(args.out, rows, delimiter=',', header=','.join(COLUMNS), comments='',
                   fmt=['%.6f'] + ['%.9g'] * 6 + ['%d'])
    except OSError as exc:
        raise InputError(f'{args.out}: cannot write the result ({exc.strerror})') from exc
    simulated = steps * engine.dt
    peak = float(np.linalg.norm(rows[:, 4:7], axis=1).max())
    print(f'{steps} steps ({simulated:.3f} s simulated) in {wall:.3f} s: real-time factor '
          f'{simulated / wall:.2f}, {steps / wall:.0f} steps/s ({args.integrator}, '
          f'{model.n_particles} particles); peak force {peak:.3f} N; wrote {args.out}')
    return 0
