"""Latency benchmark: device pose -> device wrench through the bridge and the simulator.

Runs the workstation of ``haptic-anatomy demo`` (simulator, haptic_bridge and virtual_device as
separate processes, the device publishing at 1 kHz, localhost discovery on a domain of its own)
on the default scene, watches it for ``--duration`` seconds and prints one JSON object:

- ``p50_ms``, ``p99_ms``, ``answered_fraction``: from a device pose (``measured_cp``, stamped
  with its send time) to the device wrench answering it (``servo_cf``, same stamp); the bridge
  answers each pose at once with its latest feedback from the simulator.
- ``feedback_p50_ms``, ``feedback_p99_ms``, ``feedback_answered_fraction``: from a device pose to
  the simulator's feedback wrench for it (device -> bridge -> simulator -> this process): the age
  of the simulator's answer when it reaches the bridge.
- ``physics_hz``, ``physics_target_hz``, ``real_time_factor``: the simulator's physics.
- ``cpu_percent``: per process (user + system time from /proc/<pid>/stat over the window; 100 =
  one core), ``demo`` being this process (the monitor node).
- ``targets``: p50 under 1 ms, p99 under 3 ms, at least 95 % answered; ``meets_targets``.
Noisy on a shared 2-core machine: run it on an idle one.

    .venv/bin/python bench/latency.py [--duration S] [--scene SCENE.yaml] [--domain-id N]
        [--record]     # with the session recorder running too (its file is deleted)
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from haptic_anatomy.demo.demo import run_workstation  # noqa: E402

TARGETS = {'p50_ms': 1.0, 'p99_ms': 3.0, 'answered_fraction': 0.95}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=10.0, metavar='S')
    parser.add_argument('--scene', type=Path, default=None, metavar='SCENE.yaml')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N')
    parser.add_argument('--record', action='store_true', help='run the session recorder too')
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as sessions:
        s = run_workstation(args.scene, args.duration, [], args.domain_id, startup_timeout=120.0,
                            record=Path(sessions) if args.record else None)
    meets = (s['p50_ms'] is not None and s['p50_ms'] < TARGETS['p50_ms']
             and s['p99_ms'] < TARGETS['p99_ms']
             and s['answered_fraction'] >= TARGETS['answered_fraction'])
    keys = ('p50_ms', 'p99_ms', 'answered_fraction', 'feedback_p50_ms', 'feedback_p99_ms',
            'feedback_answered_fraction', 'physics_hz', 'physics_target_hz', 'real_time_factor',
            'cpu_percent', 'device_poses', 'duration_s', 'particles', 'model_hash', 'scene')
    print(json.dumps({k: s[k] for k in keys} | {'targets': TARGETS, 'meets_targets': meets}))


if __name__ == '__main__':
    main()
