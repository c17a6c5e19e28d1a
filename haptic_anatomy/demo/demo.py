"""``haptic-anatomy demo``: the workstation on a scene, as separate processes, then a summary.

    haptic-anatomy demo [--duration S] [--scene SCENE.yaml] [--params-file FILE ...]
        [--domain-id N] [--startup-timeout S] [--record DIR | --no-record] [--json]

Builds (or loads from the cache) the scene's model, then starts the ``session_recorder``
(unless ``--no-record``), ``simulator``, ``haptic_bridge`` and ``virtual_device`` nodes as child
processes (``python -m``, the same interpreter and the same code as this command) with the
package's parameter files (``config/recorder.yaml``, ``config/simulator.yaml``,
``config/bridge.yaml``, ``config/virtual_device.yaml``), then ``config/demo.yaml`` (the probing
target on the default scene), then any ``--params-file``. The virtual device starts once the
recorder takes the simulator's steps and the tool poses, so that the session file
(``--record DIR``, default ``sessions/``) holds every step from the first and re-simulates
exactly; after the run the session is graded with the default rubric and the summary names the
HTML report written beside it. It runs on its own ROS domain (``--domain-id``, default
1 + pid % 100: the ROS 2 docs call domains 0-101 safe on Linux, whose ephemeral ports
32768-60999 hold the ports of domains 102-214, and 0 is the domain of every unconfigured ROS
graph) with localhost-only discovery. Before starting a node it looks at that domain for
:data:`~msgs_util.nodes.DISCOVERY_SETTLE_S` seconds and refuses (exit 2, naming what it found)
if another process has a node or topic there: its bridge would take that graph's device poses,
and that graph's device would feel this demo's forces.

This process is a ROS node too (:class:`Monitor`): once the loop device -> bridge -> simulator is
closed (a feedback wrench answers a device pose), it watches ``measured_cp``, ``servo_cf``,
``feedback_wrench`` and the simulator's ``/diagnostics`` for ``--duration`` seconds, and prints
(text, or one JSON object with ``--json``):

- the physics rate reached and the real-time factor (from the simulator's diagnostics);
- the pose -> wrench latency: ``p50_ms``/``p99_ms`` from a device pose to the device wrench that
  answers it (matched by stamp: the bridge answers every pose at once with its latest feedback),
  and ``feedback_p50_ms``/``feedback_p99_ms`` from a device pose to the simulator's feedback
  for it (through the bridge and the simulator), with the fraction of device poses answered;
- the peak and mean force (mean over the samples in contact), of the simulator's feedback (scene
  frame) and of the device wrench (after the bridge's limits);
- the contact time per organ (wall-clock seconds the tool held particles of it) and the CPU use
  of each process (from /proc/<pid>/stat).

Where the virtual device presses comes from the model (:func:`probe_settings`): the ``demo``
section of the parameter files names ``probe_organ`` (``liver`` in ``config/demo.yaml``), and the
target is placed on its exposed face and mapped into the device frame through the bridge's
parameters, so it follows the scene.

The children are stopped with SIGINT (the bridge sends a zero wrench) and always cleaned up: on
success, on Ctrl-C or SIGTERM (exit 130), when a child dies or the loop does not close within
``--startup-timeout`` (exit 1, with the tail of the children's logs); a child left running after
``STOP_TIMEOUT_S`` is killed. Children also get SIGTERM if this process dies
(``PR_SET_PDEATHSIG``). Exit 0 when the run went through and every child stopped cleanly.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from haptic_anatomy.grading.grade import grade
from haptic_anatomy.grading.output import write_reports
from haptic_anatomy.grading.rubric import default_rubric_path, load_rubric
from haptic_bridge.mapping import DeviceMapping
from msgs_util.convert import pose_stamped_arrays, wrench_stamped_arrays
from msgs_util.nodes import DISCOVERY_SETTLE_S, EVENT_QOS
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.errors import InputError, yaml_problem
from soft_tissue_sim.resources import default_scene, share_path

#: (node name, module, parameter file in config/), in start order
NODES = (('session_recorder', 'haptic_anatomy.recorder_node', 'recorder.yaml'),
         ('simulator', 'haptic_anatomy.simulator_node', 'simulator.yaml'),
         ('haptic_bridge', 'haptic_bridge.bridge_node', 'bridge.yaml'),
         ('virtual_device', 'haptic_bridge.virtual_device', 'virtual_device.yaml'))
RECORDER, DEVICE = 'session_recorder', 'virtual_device'
DEFAULT_RECORD_DIR = Path('sessions')
DEFAULT_DURATION_S = 10.0
STARTUP_TIMEOUT_S = 60.0
#: s after SIGINT: SIGTERM to a child still running, then SIGKILL (a node's clean shutdown
#: took over 2 s on this machine under load, and the SIGTERM then cut its exit short)
STOP_GRACE_S, STOP_TIMEOUT_S = 5.0, 10.0
#: s to wait for the simulator's diagnostics after the run
DIAGNOSTICS_TIMEOUT_S = 5.0
LOG_TAIL_LINES = 25
#: The default ROS domain is DEFAULT_DOMAINS[pid % len(DEFAULT_DOMAINS)].
DEFAULT_DOMAINS = range(1, 101)
#: s to wait, once a topic of another process is seen, for the name of a node (node names come
#: after the topics; a plain DDS participant has none)
DOMAIN_SETTLE_S = 1.0
#: names of another graph's nodes and topics given in the refusal of a domain in use
DOMAIN_LISTED = 6
#: m of free path the probe needs before the surface it presses (its rest and approach)
PROBE_REACH_M = 0.05
#: The monitor's queue per stream (messages) and how often it is emptied (s).
MONITOR_QUEUE, MONITOR_POLL_S = 1000, 0.02
_PR_SET_PDEATHSIG = 1


class DemoFailed(Exception):
    """The workstation did not run through: the message says why, with the children's logs."""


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
    """Run the nodes and the monitor; returns the summary (see the module docstring).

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
    _log(f'model of {scene} ...')
    start = time.monotonic()
    model = model_for_scene(scene)
    _log(f'model {model.hash[:12]}: {model.n_particles} particles, '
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
        _log(f'probing {probe["organ"]} at scene {probe["target_scene"]} m '
             f'(device {probe["target_device"]} m)')
    _log(f'looking for other nodes on ROS domain {domain_id} ...')
    found = {kind: names for kind, names in zip(('nodes', 'topics'), domain_users(domain_id))
             if names}
    if found:
        shown = '; '.join(f'{kind} {", ".join(names[:DOMAIN_LISTED])}'
                          + (f' and {len(names) - DOMAIN_LISTED} more'
                             if len(names) > DOMAIN_LISTED else '')
                          for kind, names in found.items())
        raise InputError(f'ROS domain {domain_id} is in use by another process ({shown}): its '
                          f'device poses and forces would mix with the demo\'s; choose a free '
                          f'domain with --domain-id N (e.g. --domain-id {domain_id % 100 + 1})')
    if session is not None:
        session.parent.mkdir(parents=True, exist_ok=True)
    _INTERRUPTED.clear()
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    workstation = Workstation(domain_id, nodes, configs, extra, overrides)
    interrupted = False
    try:
        workstation.start([name for name, _, _ in nodes if name != DEVICE])
        pids = ', '.join(f'{name} (pid {child.pid})'
                         for name, child in workstation.children.items())
        _log(f'{pids} on ROS domain {domain_id} (localhost); logs in {workstation.log_dir}')
        summary = _monitor(workstation, domain_id, duration, startup_timeout)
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


def domain_users(domain_id: int) -> tuple[list[str], list[str]]:
    """What other processes have on ROS domain ``domain_id`` (localhost discovery): the full
    names of their nodes and the topics where they have a publisher or subscription, each
    sorted; both empty if nothing showed up within DISCOVERY_SETTLE_S of discovery. Once a topic is
    seen it returns as soon as a node name is, within DOMAIN_SETTLE_S."""
    start = time.monotonic()
    context = _ros_context(domain_id)
    node = Node(f'demo_domain_check_{os.getpid()}', context=context)
    own = (node.get_name(), node.get_namespace())
    try:
        deadline = start + DISCOVERY_SETTLE_S
        while True:
            nodes, topics = _graph_of_others(node, own)
            if nodes or time.monotonic() >= deadline:
                return nodes, topics
            if topics:
                deadline = min(deadline, time.monotonic() + DOMAIN_SETTLE_S)
            time.sleep(0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _graph_of_others(node: Node, own: tuple[str, str]) -> tuple[list[str], list[str]]:
    """Nodes (full names) and topics (with an endpoint of a node that is not ``own``), sorted."""
    nodes = sorted(f'{namespace.rstrip("/")}/{name}'
                   for name, namespace in node.get_node_names_and_namespaces()
                   if (name, namespace) != own)
    topics = sorted(topic for topic, _ in node.get_topic_names_and_types()
                    if any((e.node_name, e.node_namespace) != own
                           for e in node.get_publishers_info_by_topic(topic)
                           + node.get_subscriptions_info_by_topic(topic)))
    return nodes, topics


def _ros_context(domain_id: int) -> Context:
    """An initialised rclpy context of this process on ``domain_id``, localhost discovery, with
    no signal handlers (this process handles SIGINT and SIGTERM itself)."""
    os.environ.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    return context


def grade_recording(session: Path) -> dict:
    """Grade the session file with the default rubric; its reports go beside it. Returns
    {'passed', 'items', 'report', 'data'} (a failure to grade is logged and returns the reason)."""
    try:
        graded = grade(session, load_rubric(default_rubric_path()))
        data, report = write_reports(graded, session.parent)
    except InputError as exc:
        _log(f'the session could not be graded: {exc}')
        return {'error': str(exc)}
    return {'passed': graded.report['passed'],
            'items': f'{graded.report["items_passed"]}/{graded.report["items_evaluated"]}',
            'report': str(report), 'data': str(data)}


#: Set by SIGINT or SIGTERM during a run; the monitor then ends it as Ctrl-C does.
_INTERRUPTED = threading.Event()


def _interrupt(signum, frame) -> None:
    """SIGINT, SIGTERM: end the run at the monitor's next check (within 50 ms). Raising
    KeyboardInterrupt here could land inside an rclpy callback, which turns it into a
    RuntimeError."""
    _INTERRUPTED.set()


def _log(text: str) -> None:
    print(f'[demo] {text}', file=sys.stderr, flush=True)


# --- the probing target --------------------------------------------------------------------------

def node_parameters(files: list[Path]) -> dict[str, dict]:
    """node name -> parameters, from the ``name: {ros__parameters: {...}}`` sections of ROS
    parameter files, later files overriding earlier ones (as ``--params-file`` does)."""
    merged: dict[str, dict] = {}
    for path in files:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as exc:
            raise InputError(f'{path}: cannot read the ROS parameter file '
                             f'({exc.strerror or exc})') from exc
        except yaml.YAMLError as exc:
            raise InputError(f'{path}: not a valid ROS parameter file '
                             f'({yaml_problem(exc)})') from exc
        if not isinstance(data, dict):
            raise InputError(f'{path}: a ROS parameter file maps node names to sections')
        for node, section in data.items():
            if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
                merged.setdefault(str(node).lstrip('/'), {}).update(section['ros__parameters'])
    return merged


def probe_settings(model: TissueModel, params: dict[str, dict]) -> dict | None:
    """Where the virtual device presses: the ``demo`` section's ``probe_organ`` (empty or absent:
    keep the virtual device's own ``target``), through the bridge's mapping.

    Returns {'organ', 'target_scene', 'target_device'} (m) or None.
    """
    organ = params.get('demo', {}).get('probe_organ', '')
    if not organ:
        return None
    try:
        bridge, device = params['haptic_bridge'], params['virtual_device']
        mapping = DeviceMapping.from_parameters(bridge)
        direction = np.asarray(device['press_direction'], dtype=float)
        radius = float(params['simulator']['tool_radius'])
    except KeyError as exc:
        raise InputError(f'the parameter files set no {exc.args[0]} (needed to place the probe '
                         f'on {organ!r})') from None
    scene_direction = mapping.matrix @ direction
    target = probe_target(model, organ, scene_direction, radius)
    low, high = np.asarray(bridge.get('workspace_min', [-math.inf] * 3)), \
        np.asarray(bridge.get('workspace_max', [math.inf] * 3))
    if np.any(target < low) or np.any(target > high):
        raise InputError(f'the probe target {target.round(4).tolist()} on {organ!r} is outside '
                         f'the bridge workspace {low.tolist()} .. {high.tolist()}')
    device_target, _ = mapping.unmap_pose(target, np.array((0.0, 0.0, 0.0, 1.0)))
    return {'organ': organ, 'target_scene': [round(float(v), 5) for v in target],
            'target_device': [round(float(v), 5) for v in device_target]}


def probe_target(model: TissueModel, organ: str, direction: np.ndarray,
                 radius: float, reach: float = PROBE_REACH_M) -> np.ndarray:
    """Scene point (3,) m for the centre of a sphere tool of ``radius`` that touches ``organ``
    at rest, coming along ``direction`` (3,) (the press direction, scene frame).

    The touched particle is one of the organ's free surface particles with no tissue (any organ,
    hard tissue, the organ itself) within 2 radius of the tool's straight path over ``reach`` m
    before it: among those, the one nearest the middle of that exposed face.
    """
    try:
        index = model.organ_index(organ)
    except KeyError as exc:
        raise InputError(f'probe_organ: {exc.args[0]}') from None
    up = -np.asarray(direction, dtype=float)
    up /= np.linalg.norm(up)
    x = model.rest_positions
    obstacles = np.vstack([x, model.hard_vertices])
    height = obstacles @ up                                     # (k,) along the approach
    across = obstacles - np.outer(height, up)                   # (k, 3) in the plane across it
    surface = np.unique(model.surface_triangles)
    own = surface[(model.particle_organ[surface] == index) & ~model.fixed[surface]]
    clear = []
    for i in own:
        ahead = (height > height[i] + 1e-9) & (height < height[i] + reach)
        near = np.einsum('ij,ij->i', across[ahead] - across[i], across[ahead] - across[i])
        if not np.any(near < (2.0 * radius) ** 2):
            clear.append(i)
    if not clear:
        raise InputError(f'probe_organ: no surface of {organ!r} can be reached along '
                         f'{(-up).round(3).tolist()} without touching other tissue first')
    middle = across[clear].mean(axis=0)
    best = clear[int(np.argmin(np.linalg.norm(across[clear] - middle, axis=1)))]
    return x[best] + radius * up


# --- the child processes -------------------------------------------------------------------------

def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (Linux), whatever kills it."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class Workstation:
    """The node processes, each with its log file; :meth:`stop` always ends them.

    domain_id : their ROS domain
    nodes : (name, module, parameter file name) of each node (of :data:`NODES`), in start order
    node_configs : the parameter file of each node, in order
    extra_params : parameter files loaded after them by every node
    overrides : node name -> {parameter: value}, set last (``-p name:=value``)
    """

    def __init__(self, domain_id: int, nodes: list[tuple[str, str, str]],
                 node_configs: list[Path], extra_params: list[Path],
                 overrides: dict[str, dict]) -> None:
        self.domain_id = domain_id
        self.nodes = nodes
        self.node_configs = node_configs
        self.extra_params = extra_params
        self.overrides = overrides
        self.log_dir = Path(tempfile.mkdtemp(prefix='haptic-anatomy-demo-'))
        self.children: dict[str, subprocess.Popen] = {}

    def environment(self) -> dict[str, str]:
        """The children's environment: own domain, localhost discovery, this code first."""
        env = dict(os.environ, ROS_DOMAIN_ID=str(self.domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
        code = str(Path(__file__).resolve().parents[2])
        env['PYTHONPATH'] = os.pathsep.join([code] + [p for p in
                                                      env.get('PYTHONPATH', '').split(os.pathsep)
                                                      if p])
        return env

    def start(self, names: list[str]) -> None:
        """Start the named nodes (of ``nodes``)."""
        env = self.environment()
        for (name, module, _), config in zip(self.nodes, self.node_configs):
            if name not in names:
                continue
            # -P: the working folder does not shadow the code of this demo (PYTHONPATH)
            command = [sys.executable, '-P', '-m', module, '--ros-args', '--params-file',
                       str(config)]
            for extra in self.extra_params:
                command += ['--params-file', str(extra)]
            for key, value in self.overrides.get(name, {}).items():
                command += ['-p', f'{key}:={json.dumps(value)}']
            with (self.log_dir / f'{name}.log').open('w') as log:
                self.children[name] = subprocess.Popen(
                    command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=env, start_new_session=True, preexec_fn=_die_with_parent)

    def check(self) -> None:
        """Raise DemoFailed if a child has ended."""
        dead = {name: child.returncode for name, child in self.children.items()
                if child.poll() is not None}
        if dead:
            raise DemoFailed(f'{", ".join(dead)} ended early (exit status '
                             f'{", ".join(str(c) for c in dead.values())})\n{self.tails(dead)}')

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system, s) of each running child, from /proc/<pid>/stat."""
        return {name: _cpu_seconds(child.pid) for name, child in self.children.items()
                if child.poll() is None}

    def stop(self) -> dict[str, int]:
        """Stop every child (the device first); returns their exit codes.

        SIGINT first; SIGTERM to those still running after STOP_GRACE_S (a SIGINT that arrives
        while a node is still importing can be swallowed by a library's catch-all import guard;
        once a node runs, SIGTERM is its clean shutdown too, before that it ends the process);
        SIGKILL after STOP_TIMEOUT_S.
        """
        handlers = {sig: signal.signal(sig, signal.SIG_IGN)       # a second Ctrl-C must not
                    for sig in (signal.SIGINT, signal.SIGTERM)}    # cut the cleanup short
        try:
            self._signal_children()
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        return {name: child.returncode for name, child in self.children.items()}

    def _signal_children(self) -> None:
        start = time.monotonic()
        for sig, until in ((signal.SIGINT, STOP_GRACE_S), (signal.SIGTERM, STOP_TIMEOUT_S),
                           (signal.SIGKILL, None)):
            running = [(name, child) for name, child in reversed(self.children.items())
                       if child.poll() is None]
            if not running:
                break
            if sig == signal.SIGKILL:
                _log(f'{", ".join(name for name, _ in running)} did not stop within '
                     f'{STOP_TIMEOUT_S:g} s: killed')
            for _, child in running:
                child.send_signal(sig)
            for _, child in running:
                try:
                    child.wait(None if until is None
                               else max(0.0, start + until - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass

    def tails(self, names) -> str:
        """The last lines of the named children's logs."""
        parts = []
        for name in names:
            path = self.log_dir / f'{name}.log'
            lines = path.read_text(errors='replace').splitlines() if path.exists() else []
            parts.append(f'--- {path} (last {LOG_TAIL_LINES} lines) ---\n'
                         + '\n'.join(lines[-LOG_TAIL_LINES:]))
        return '\n'.join(parts)

    def remove_logs(self) -> None:
        shutil.rmtree(self.log_dir, ignore_errors=True)


def _cpu_seconds(pid: int | str) -> float:
    """utime + stime (s) of a process, from /proc/<pid>/stat (0 if it is gone)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return 0.0
    fields = stat[stat.rindex(')') + 2:].split()     # after the command name, from field 3
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


# --- the monitor ---------------------------------------------------------------------------------

def _monitor(workstation: Workstation, domain_id: int, duration: float,
             startup_timeout: float) -> dict:
    """Wait for the loop to close, watch it for ``duration`` s, return the measured figures."""
    context = _ros_context(domain_id)
    executor = EventsExecutor(context=context)
    monitor = Monitor(context)
    executor.add_node(monitor)

    def spin_while(condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while condition():
            if _INTERRUPTED.is_set():
                raise KeyboardInterrupt
            workstation.check()
            if time.monotonic() >= deadline:
                return False
            executor.spin_once(timeout_sec=0.05)
        return True

    try:
        if RECORDER in workstation.children:
            # the device starts once the recorder takes the simulator's steps and the tool poses
            # (as the simulator does): the session then holds every step and its pose
            if not spin_while(lambda: not (monitor.count_subscribers('physics_step') >= 1 and
                                           monitor.count_subscribers('tool_pose') >= 2),
                              startup_timeout):
                raise DemoFailed(f'the recorder did not subscribe within {startup_timeout:g} s\n'
                                 f'{workstation.tails(workstation.children)}')
        workstation.start([DEVICE])
        _log(f'{DEVICE} (pid {workstation.children[DEVICE].pid}) started')
        if not spin_while(lambda: not (monitor.loop_closed and monitor.diagnostics),
                          startup_timeout):
            raise DemoFailed(f'the loop did not close within {startup_timeout:g} s (device poses '
                             f'seen: {monitor.seen_poses}, loop closed: {monitor.loop_closed})\n'
                             f'{workstation.tails(workstation.children)}')
        cpu0, own0, wall0 = workstation.cpu_seconds(), _cpu_seconds('self'), time.monotonic()
        monitor.start_window()
        _log(f'probing for {duration:g} s ...')
        spin_while(lambda: True, duration)
        monitor.end_window()
        cpu1, own1, wall1 = workstation.cpu_seconds(), _cpu_seconds('self'), time.monotonic()
        spin_while(lambda: monitor.diagnostics_end is None, DIAGNOSTICS_TIMEOUT_S)
    finally:
        executor.remove_node(monitor)
        monitor.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
    wall = wall1 - wall0
    cpu = {name: 100.0 * (cpu1.get(name, 0.0) - cpu0[name]) / wall for name in cpu0}
    cpu['demo'] = 100.0 * (own1 - own0) / wall
    return monitor.summary(wall) | {'cpu_percent': {k: round(v, 1) for k, v in cpu.items()}}


#: Bulk CDR decoding of each stream's type.
_ARRAYS = {PoseStamped: pose_stamped_arrays, WrenchStamped: wrench_stamped_arrays}


class Monitor(Node):
    """Watches device poses, device wrenches, feedback and the simulator's diagnostics.

    The three streams are raw subscriptions of a second node that no executor spins, with a deep
    queue, emptied by a timer (as the session recorder does): no message is lost to this
    process's own scheduling, none is deserialised into Python objects (each poll's batch is
    decoded with numpy), and each gets the middleware's receive time, so a late poll does not
    count as latency.
    """

    def __init__(self, context) -> None:
        super().__init__('demo_monitor', context=context)
        self.window: list[float] = [math.inf, math.inf]    # ns, [start, end) of the recording
        self.loop_closed = False             # a feedback wrench answered a device pose
        self.seen_poses = 0
        self._recent: dict[int, None] = {}   # stamps of the latest device poses
        self.poses: set[int] = set()         # device poses sent during the recording
        self.device_latency: dict[int, float] = {}     # stamp -> s, first servo_cf
        self.feedback_latency: dict[int, float] = {}   # stamp -> s, first feedback
        self.device_force: list[float] = []  # N, |F| of every servo_cf received in it
        self.feedback_force: list[float] = []
        self.diagnostics: dict[str, str] | None = None      # latest simulator values
        self.diagnostics_start: dict[str, str] | None = None
        self.diagnostics_end: dict[str, str] | None = None
        self._io = Node('demo_monitor_streams', context=context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=MONITOR_QUEUE,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
        self._streams = [(self._io.create_subscription(msg_type, topic, lambda _: None, qos,
                                                       raw=True), msg_type, handler)
                         for topic, msg_type, handler in (
                             ('measured_cp', PoseStamped, self._on_pose),
                             ('servo_cf', WrenchStamped, self._on_device_wrench),
                             ('feedback_wrench', WrenchStamped, self._on_feedback))]
        self.create_timer(MONITOR_POLL_S, self._poll)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 EVENT_QOS)

    def start_window(self) -> None:
        self._poll()
        self.window[0] = time.time_ns()

    def end_window(self) -> None:
        self.window[1] = time.time_ns()
        self._poll()

    def _in_window(self, t: int) -> bool:
        return self.window[0] <= t < self.window[1]

    def _poll(self) -> None:
        for subscription, msg_type, handler in self._streams:
            handle = subscription.handle
            taken = []
            with handle:
                while (message := handle.take_message(msg_type, True)) is not None:
                    taken.append(message)
            if not taken:
                continue
            decoded = _ARRAYS[msg_type]([data for data, _ in taken])
            forces = np.linalg.norm(decoded.values[:, :3], axis=1)   # of wrenches
            for (_, info), stamp, force, valid in zip(taken, decoded.stamps.tolist(),
                                                      forces.tolist(), decoded.valid):
                if valid:
                    handler(stamp, force, info['received_timestamp'] or time.time_ns())

    def _on_pose(self, stamp: int, _force: float, _received: int) -> None:
        self.seen_poses += 1
        self._recent[stamp] = None
        if len(self._recent) > 2000:
            del self._recent[next(iter(self._recent))]
        if self._in_window(stamp):           # the stamp is the device's send time
            self.poses.add(stamp)

    def _on_device_wrench(self, stamp: int, force: float, received: int) -> None:
        if self._in_window(received):
            self.device_force.append(force)
        if stamp in self.poses and stamp not in self.device_latency:
            self.device_latency[stamp] = (received - stamp) * 1e-9

    def _on_feedback(self, stamp: int, force: float, received: int) -> None:
        self.loop_closed = self.loop_closed or stamp in self._recent
        if self._in_window(received):
            self.feedback_force.append(force)
        if stamp in self.poses and stamp not in self.feedback_latency:
            self.feedback_latency[stamp] = (received - stamp) * 1e-9

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith('simulator'):
                self.diagnostics = {v.key: v.value for v in status.values}
                now = time.time_ns()
                if now >= self.window[0] and self.diagnostics_start is None:
                    self.diagnostics_start = self.diagnostics
                elif now >= self.window[1] and self.diagnostics_end is None:
                    self.diagnostics_end = self.diagnostics

    def destroy_node(self) -> None:
        self._io.destroy_node()
        super().destroy_node()

    def summary(self, wall: float) -> dict:
        """The figures of the recording (``wall`` s long); see the module docstring."""
        start = self.diagnostics_start or {}
        end = self.diagnostics_end or self.diagnostics or {}

        def delta(key: str) -> float:
            return float(end.get(key, 'nan')) - float(start.get(key, 'nan'))
        running = delta('running_time_s')
        organs = sorted(k.split('/', 1)[1] for k in end if k.startswith('contact_time_s/'))
        device = np.array(list(self.device_latency.values())) * 1e3
        feedback = np.array(list(self.feedback_latency.values())) * 1e3
        return {
            'duration_s': round(wall, 3),
            'physics_hz': _round(delta('steps') / running),
            'physics_target_hz': _round(float(end.get('target_rate_hz', 'nan'))),
            'real_time_factor': _round(delta('simulated_time_s') / running, 3),
            'device_poses': len(self.poses),
            'answered_fraction': _round(len(self.device_latency) / max(len(self.poses), 1),
                                        4),
            'p50_ms': _percentile(device, 50), 'p99_ms': _percentile(device, 99),
            'feedback_answered_fraction': _round(
                len(self.feedback_latency) / max(len(self.poses), 1), 4),
            'feedback_p50_ms': _percentile(feedback, 50),
            'feedback_p99_ms': _percentile(feedback, 99),
            **_force_figures('force', self.feedback_force),
            **_force_figures('device_force', self.device_force),
            'contact_time_s': {o: _round(delta(f'contact_time_s/{o}'), 3) for o in organs},
        }


def _round(value: float, digits: int = 1) -> float | None:
    return round(value, digits) if math.isfinite(value) else None


def _percentile(samples: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(samples, q)), 3) if len(samples) else None


def _force_figures(prefix: str, magnitudes: list[float]) -> dict:
    """Peak and mean (over the samples in contact, |F| > 0) of force magnitudes, N."""
    values = np.array(magnitudes)
    touching = values[values > 0]
    return {f'{prefix}_peak_N': round(float(values.max()), 4) if len(values) else 0.0,
            f'{prefix}_mean_N': round(float(touching.mean()), 4) if len(touching) else 0.0}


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
