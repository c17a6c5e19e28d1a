"""Force steps and swings at the device: the bridge's safety filter against hostile simulators.

Each simulator answers every tool pose at once, by the device time t of its stamp:
``alternating_1ms`` (+-50 N along z, the sign changing every message), ``alternating_50Hz``,
``alternating_10Hz``; ``press`` (a 2.5 N half cosine over 1 s, held 1 s, released over 1 s,
0.5 s at rest); ``taps_2Hz`` (3 N at once for 0.1 s, twice a second: a hard surface tapped),
``taps_5Hz`` (3 N for 0.1 s, 0.1 s apart). For each, on what the device receives: the largest
force and the largest step between two consecutive commands (N; ``max_step_1ms_N`` between two
answering poses 1 ms apart, so that no command was lost in between), the swings per second (changes
between reversals of the z force) of 0.5 N or more, 3 N or more and 6 N or more (over the full
+-3.3 N range), and the RMS of the output's lag behind the target clamped to the peak (N).
Prints one JSON object, by ``SIMULATOR/CLOCK``. The limits are the defaults (a Touch), but no
continuous limit, which would clamp any long run to 0.88 N.

Without ``--dds``: :class:`haptic_bridge.safety.SafetyFilter` (no ROS) as the bridge drives it,
for ``--seconds`` of a 1 kHz device (stamps 1 ms apart), each pose handled on the bridge's clock
``even`` (0.3 ms after its stamp) or ``late`` (the executor stalls 10 ms every 100 ms and then
handles only the newest pose: the bridge takes device poses with depth 1). With ``--dds``
(clock ``dds``): the bridge node as a child process, and in this process a device publishing
poses at 1 kHz (stamped with its monotonic clock) that keeps what it receives, and the
simulator, which adds ``device_poses`` (published); on ``ROS_DOMAIN_ID`` (keep it free of
other nodes).

    .venv/bin/python bench/oscillation.py [--seconds S] [--dds]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / 'test')]

from support import swings  # noqa: E402

from haptic_bridge.safety import SafetyFilter, SafetyLimits  # noqa: E402

DT = 0.001          # s, the device's period
PEAK = SafetyLimits().peak_force


def _alternating(half_period: float):
    return lambda t: 50.0 if int(t / half_period + 1e-6) % 2 == 0 else -50.0


def _press(t: float) -> float:
    t = t % 3.5
    return 2.5 * (1.0 - math.cos(math.pi * min(t, max(3.0 - t, 0.0), 1.0))) / 2.0


def _taps(period: float):
    return lambda t: 3.0 if t % period < 0.1 else 0.0


SIMULATORS = {'alternating_1ms': _alternating(0.001), 'alternating_50Hz': _alternating(0.01),
              'alternating_10Hz': _alternating(0.05), 'press': _press, 'taps_2Hz': _taps(0.5),
              'taps_5Hz': _taps(0.2)}


def handled(clock: str, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which poses the bridge handles, and when: (indices (k,), bridge times (k,) s)."""
    now = stamps + 0.0003
    if clock == 'even':
        return np.arange(len(stamps)), now
    stall = (stamps % 0.1) < 0.01                     # the executor is stalled
    keep = ~stall | ~np.roll(stall, -1)               # after a stall, the newest pose only
    now = np.where(stall, (np.floor(stamps / 0.1) * 0.1 + 0.01), now)
    return np.flatnonzero(keep), now[keep]


def figures(stamps: np.ndarray, force: np.ndarray, target: np.ndarray, seconds: float) -> dict:
    """The figures of the module docstring: stamps (k,) s of the poses answered by the forces
    (k,) N received, in order; target (k,) N."""
    swung = swings(np.concatenate(([0.0], force)))
    lag = np.clip(target, -PEAK, PEAK) - force
    steps = np.abs(np.diff(force))
    return {'commands': len(force),
            'max_force_N': round(float(np.abs(force).max()), 4),
            'max_step_N': round(float(steps.max()), 4),
            'max_step_1ms_N': round(float(steps[np.diff(stamps) < 1.5 * DT].max()), 4),
            **{f'swings_{least}N_per_s': round(float((swung >= least).sum()) / seconds, 1)
               for least in (0.5, 3.0, 6.0)},
            'rms_lag_N': round(math.sqrt(float(np.mean(np.square(lag)))), 4)}


def run(simulator: str, clock: str, seconds: float) -> dict:
    """One case through the filter alone."""
    answer = SIMULATORS[simulator]
    filt = SafetyFilter(SafetyLimits(continuous_force=0.0))
    stamps = np.arange(round(seconds / DT)) * DT
    index, times = handled(clock, stamps)
    force, target = [], []
    for t, now in zip(stamps[index], times):
        stamp = round(t * 1e9)
        filt.note_pose(now, stamp)
        target.append(answer(t))
        filt.set_feedback(np.array([0.0, 0.0, target[-1]]), np.zeros(3), now, stamp)
        force.append(filt.output(now)[0][2])
    return figures(stamps[index], np.array(force), np.array(target), seconds)


def run_dds(seconds: float) -> dict:
    """Every case over DDS, through one bridge process (2 s at rest between the cases)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from support import pose_stamped, spin_until, wrench_stamped, wrench_stamped_from_msg

    from msgs_util.convert import pose_from_msg
    from msgs_util.nodes import STREAM_QOS

    bridge = subprocess.Popen([sys.executable, '-m', 'haptic_bridge.bridge_node', '--ros-args',
                               '-p', 'continuous_force:=0.0', '-p', 'diagnostics_rate:=0.0'],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    node = rclpy.create_node('oscillation_bench', context=context)
    executor.add_node(node)
    case = {'answer': lambda t: 0.0, 'start': 0, 'received': None, 'poses': 0}
    poses = node.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
    feedback = node.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)

    def answer(msg: PoseStamped) -> None:            # the simulator
        stamp = pose_from_msg(msg)[2]
        force = case['answer']((stamp - case['start']) * 1e-9)
        feedback.publish(wrench_stamped(np.array([0.0, 0.0, force]), np.zeros(3), stamp,
                                        'scene'))

    def receive(msg: WrenchStamped) -> None:         # the device
        force, _, stamp, _ = wrench_stamped_from_msg(msg)
        if case['received'] is not None and stamp >= case['start']:
            case['received'].append((stamp, force[2]))
    node.create_subscription(PoseStamped, 'tool_pose', answer, STREAM_QOS)
    node.create_subscription(WrenchStamped, 'servo_cf', receive, STREAM_QOS)
    def publish_pose() -> None:                      # the device
        poses.publish(pose_stamped(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]),
                                   time.monotonic_ns(), 'device'))
        case['poses'] += 1
    node.create_timer(DT, publish_pose)
    results = {}
    try:
        assert spin_until(executor, lambda: feedback.get_subscription_count() >= 1
                          and poses.get_subscription_count() >= 1, 30.0), 'no bridge'
        for simulator, answer_at in SIMULATORS.items():
            case.update(answer=lambda t: 0.0, received=None)
            spin_until(executor, lambda: False, 2.0)
            case.update(answer=answer_at, start=time.monotonic_ns(), received=[], poses=0)
            spin_until(executor, lambda: False, seconds)
            stamps, force = np.array(sorted(case['received'])).T
            target = [answer_at((stamp - case['start']) * 1e-9) for stamp in stamps]
            results[f'{simulator}/dds'] = figures((stamps - case['start']) * 1e-9, force,
                                                  np.array(target), seconds)
            results[f'{simulator}/dds']['device_poses'] = case['poses']
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
        bridge.terminate()
        bridge.wait(10)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=7.0, metavar='S')
    parser.add_argument('--dds', action='store_true', help='through the bridge node over DDS')
    args = parser.parse_args()
    if args.dds:
        print(json.dumps(run_dds(args.seconds)))
    else:
        print(json.dumps({f'{simulator}/{clock}': run(simulator, clock, args.seconds)
                          for simulator in SIMULATORS for clock in ('even', 'late')}))


if __name__ == '__main__':
    main()
