"""The demo's process supervisor: the workstation's nodes as child processes (``python -m``,
this interpreter and this code), each with its log file, stopped in every case (SIGINT, then
SIGTERM, then SIGKILL; SIGTERM too if this process dies).
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RECORDER, DEVICE = 'session_recorder', 'virtual_device'
#: s after SIGINT: SIGTERM to a child still running, then SIGKILL (why: docs/demo.md)
STOP_GRACE_S, STOP_TIMEOUT_S = 5.0, 10.0
LOG_TAIL_LINES = 25
_PR_SET_PDEATHSIG = 1


class DemoFailed(Exception):
    """The workstation did not run through: the message says why, with the children's logs."""



def log(text: str) -> None:
    """A line of the demo's progress on stderr."""
    print(f'[demo] {text}', file=sys.stderr, flush=True)



def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (Linux), whatever kills it."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class Workstation:
    """The node processes, each with its log file; :meth:`stop` always ends them.

    domain_id : their ROS domain
    nodes : (name, module, parameter file name) of each node (of
        :data:`~haptic_anatomy.workstation_nodes.NODES`), in start order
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
        return {name: process_cpu_seconds(child.pid) for name, child in self.children.items()
                if child.poll() is None}

    def stop(self) -> dict[str, int]:
        """Stop every child (the device first); returns their exit codes.

        SIGINT first; SIGTERM to those still running after STOP_GRACE_S; SIGKILL after
        STOP_TIMEOUT_S (why: ``docs/demo.md``).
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
                log(f'{", ".join(name for name, _ in running)} did not stop within '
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


def process_cpu_seconds(pid: int | str) -> float:
    """utime + stime (s) of a process, from /proc/<pid>/stat (0 if it is gone)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return 0.0
    fields = stat[stat.rindex(')') + 2:].split()     # after the command name, from field 3
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
