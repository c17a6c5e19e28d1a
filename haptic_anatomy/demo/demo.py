"""``haptic-anatomy demo``: the workstation on a scene, as separate processes, then a summary.

    haptic-anatomy demo [--duration S] [--scene SCENE.yaml] [--params-file FILE ...]
        [--domain-id N] [--startup-timeout S] [--record DIR | --no-record] [--json]

:func:`run_workstation` builds the scene's model, checks that the ROS domain is free
(:mod:`.domain`), places the probe on the model (:mod:`.probe`), starts the nodes
(:mod:`.supervisor`), watches them (:mod:`.monitor`), stops them and grades the recording;
:func:`format_summary` gives the summary as text (rates in Hz, latencies in ms, forces in N,
times in s, CPU use in %). Exit status: 0 when the run went through and every child stopped
cleanly, 1 when it did not (with the tail of the children's logs), 2 for bad input (a domain in
use included), 130 on Ctrl-C or SIGTERM. How the demo runs the workstation, and why:
``docs/demo.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from haptic_anatomy.grading.grade import grade
from haptic_anatomy.grading.output import write_reports
from haptic_anatomy.grading.rubric import default_rubric_path, load_rubric
from haptic_anatomy.workstation_nodes import NODES
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.resources import default_scene, share_path

from .domain import DEFAULT_DOMAINS, check_domain_free
from .monitor import INTERRUPTED, interrupt, watch
from .probe import node_parameters, probe_settings
from .supervisor import DEVICE, RECORDER, DemoFailed, Workstation, log

DEFAULT_RECORD_DIR = Path('sessions')
DEFAULT_DURATION_S = 10.0
STARTUP_TIMEOUT_S = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--duration', type=float, default=DEFAULT_DURATION_S, metavar='S',
                        help=f'seconds of probing to summarise (default {DEFAULT_DURATION_S:g})')
    parser.add_argument('--scene', type=Path, default=None, metavar='SCENE.yaml',
                        help='scene to simulate (default: the built-in default scene)')
    parser.add_argument('--params-file', type=Path, action='append', default=[],
                        metavar='FILE', dest='params_files',
                        help='extra ROS parameter file for the nodes, loaded last (repeatable)')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N',
                        help='ROS domain of the demo, refused if another process uses it '
                             '(default: 1 + pid %% 100)')
    parser.add_argument('--startup-timeout', type=float, default=STARTUP_TIMEOUT_S, metavar='S',
                        help=f'seconds for the nodes to close the loop (default '
                             f'{STARTUP_TIMEOUT_S:g})')
    parser.add_argument('--record', type=Path, default=DEFAULT_RECORD_DIR, metavar='DIR',
                        help=f'folder of the session recording (default {DEFAULT_RECORD_DIR}/)')
    parser.add_argument('--no-record', action='store_const', const=None, dest='record',
                        help='do not record the session')
    parser.add_argument('--json', action='store_true', help='print the summary as one JSON object')


def run(args: argparse.Namespace) -> int:
    try:
        summary = run_workstation(args.scene, args.duration, args.params_files, args.domain_id,
                                  args.startup_timeout, args.record)
    except DemoFailed as exc:
        print(f'haptic-anatomy demo: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('haptic-anatomy demo: interrupted; the nodes are stopped', file=sys.stderr)
        return 130
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


def run_workstation(scene: Path | None, duration: float, params_files: list[Path],
                    domain_id: int | None, startup_timeout: float,
                    record: Path | None = None) -> dict:
    """Run the nodes and the monitor; returns the summary (``docs/demo.md``).

    record : folder of the session file (None: no recorder)

    Raises InputError for a bad scene, duration or parameter file, or if another process has
    nodes or topics on the ROS domain (both before anything starts), DemoFailed if the run does
    not go through, KeyboardInterrupt on Ctrl-C or SIGTERM; the children are stopped in every
    case.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f'--duration must be a positive number of seconds, got {duration}')
    if domain_id is None:
        domain_id = DEFAULT_DOMAINS[os.getpid() % len(DEFAULT_DOMAINS)]
    if not 0 <= domain_id <= 232:
        raise InputError(f'--domain-id must be 0 to 232, got {domain_id}')
    scene = (scene or default_scene()).resolve()
    nodes = [node for node in NODES if record is not None or node[0] != RECORDER]
    configs = [share_path('config', name) for _, _, name in nodes]
    demo_config = share_path('config', 'demo.yaml')
    for path in [*configs, demo_config, *params_files]:
        if not Path(path).is_file():
            raise InputError(f'{path}: no such parameter file')
    log(f'model of {scene} ...')
    start = time.monotonic()
    model = model_for_scene(scene)
    log(f'model {model.hash[:12]}: {model.n_particles} particles, '
         f'{", ".join(o.name for o in model.organs)} ({time.monotonic() - start:.1f} s)')

    extra = [demo_config, *(Path(p).resolve() for p in params_files)]
    overrides = {'simulator': {'scene': str(scene)}}
    session = None
    if record is not None:
        session_id = time.strftime('%Y%m%dT%H%M%SZ', time.gmtime()) + f'-demo{os.getpid()}'
        session = (record / f'session_{session_id}.mcap').resolve()
        overrides[RECORDER] = {'output': str(session), 'session_id': session_id,
                               'scene_path': str(scene), 'model_hash': model.hash,
                               'discovery_period': 0.1}
    probe = probe_settings(model, node_parameters(configs + extra))
    if probe is not None:
        overrides['virtual_device'] = {'target': probe['target_device']}
        log(f'probing {probe["organ"]} at scene {probe["target_scene"]} m '
             f'(device {probe["target_device"]} m)')
    log(f'looking for other nodes on ROS domain {domain_id} ...')
    check_domain_free(domain_id)
    if session is not None:
        session.parent.mkdir(parents=True, exist_ok=True)
    INTERRUPTED.clear()
    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    workstation = Workstation(domain_id, nodes, configs, extra, overrides)
    interrupted = False
    try:
        workstation.start([name for name, _, _ in nodes if name != DEVICE])
        pids = ', '.join(f'{name} (pid {child.pid})'
                         for name, child in workstation.children.items())
        log(f'{pids} on ROS domain {domain_id} (localhost); logs in {workstation.log_dir}')
        summary = watch(workstation, domain_id, duration, startup_timeout)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        exits = workstation.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if interrupted:
            workstation.remove_logs()
    failed = {name: code for name, code in exits.items() if code != 0}
    if failed:
        raise DemoFailed(f'nodes did not stop cleanly: {failed}\n{workstation.tails(failed)}')
    workstation.remove_logs()
    if session is not None:
        summary['grade'] = grade_recording(session)
    summary.update(scene=str(scene), model_hash=model.hash, particles=model.n_particles,
                   domain_id=domain_id, probe=probe, exit_codes=exits,
                   session_file=str(session) if session else None)
    return summary



def grade_recording(session: Path) -> dict:
    """Grade the session file with the default rubric; its reports go beside it. Returns
    {'passed', 'items', 'report', 'data'} (a failure to grade is logged and returns the reason)."""
    try:
        graded = grade(session, load_rubric(default_rubric_path()))
        data, report = write_reports(graded, session.parent)
    except InputError as exc:
        log(f'the session could not be graded: {exc}')
        return {'error': str(exc)}
    return {'passed': graded.report['passed'],
            'items': f'{graded.report["items_passed"]}/{graded.report["items_evaluated"]}',
            'report': str(report), 'data': str(data)}



def format_summary(s: dict) -> str:
    """The summary as text, one figure per line."""
    def ms(value):
        return 'n/a' if value is None else f'{value:.3f} ms'
    contact = ', '.join(f'{organ} {t:.2f} s' for organ, t in s['contact_time_s'].items())
    cpu = ', '.join(f'{name} {p:.0f}%' for name, p in s['cpu_percent'].items())
    keeps_up = (s['real_time_factor'] or 0.0) >= 0.95
    lines = [
        f'haptic-anatomy demo: {s["duration_s"]:.1f} s of probing on {s["scene"]} '
        f'({s["particles"]} particles, model {s["model_hash"][:12]}, ROS domain '
        f'{s["domain_id"]})',
        f'  physics rate      {s["physics_hz"]} Hz of {s["physics_target_hz"]} Hz, real-time '
        f'factor {s["real_time_factor"]}'
        + ('' if keeps_up else ' (the force between steps comes from the linear contact model)'),
        f'  pose -> wrench    p50 {ms(s["p50_ms"])}, p99 {ms(s["p99_ms"])} '
        f'({s["answered_fraction"]:.1%} of {s["device_poses"]} device poses answered)',
        f'  through simulator p50 {ms(s["feedback_p50_ms"])}, p99 {ms(s["feedback_p99_ms"])} '
        f'(device pose -> feedback wrench, {s["feedback_answered_fraction"]:.1%} answered)',
        f'  force             peak {s["force_peak_N"]:.3f} N, mean {s["force_mean_N"]:.3f} N in '
        f'contact (simulator); at the device peak {s["device_force_peak_N"]:.3f} N, mean '
        f'{s["device_force_mean_N"]:.3f} N',
        f'  contact time      {contact or "none"}'
        + (f' (pressing {s["probe"]["organ"]} at scene {s["probe"]["target_scene"]} m)'
           if s.get('probe') else ''),
        f'  CPU               {cpu}',
    ]
    if s.get('session_file'):
        graded = s.get('grade', {})
        lines.append(f'  session           {s["session_file"]}')
        lines.append('  grade             ' + (
            f'{"passed" if graded["passed"] else "failed"} ({graded["items"]} rubric items); '
            f'report {graded["report"]}' if 'report' in graded
            else f'not graded: {graded.get("error", "no recording")}'))
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m haptic_anatomy.demo.demo [ARGS]``: the same as ``haptic-anatomy demo [ARGS]``."""
    parser = argparse.ArgumentParser(prog='haptic-anatomy demo',
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except InputError as exc:
        print(f'haptic-anatomy demo: error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    raise SystemExit(main())
