"""Re-simulation of a recorded session: the same poses through the same mapping and engine, offline.

``haptic-anatomy resimulate FILE [--scene SCENE.yaml] [--json]`` rebuilds what the workstation
computed during a session from what the recording holds, with no ROS graph and as fast as the
machine allows, and compares it with what was recorded:

1. the device poses (``measured_cp``) and buttons (``joy``), in receive order, go through the
   bridge's checks (:func:`haptic_bridge.mapping.check_device_pose`, and the order of the stamps,
   :class:`~haptic_bridge.mapping.StampOrder`, in receive time) and its mapping
   (:class:`~haptic_bridge.mapping.DeviceMapping` with the clutch),
   built from the bridge parameters the session recorded: this gives the tool pose of each device
   stamp, compared with the recorded ``tool_pose``;
2. the engine is built from the simulator parameters and the model attached to the session (in
   files without one, the model of the scene the session recorded: the file at the recorded
   scene path if its content is unchanged, else the attached copy), which must have the recorded
   model hash;
3. each recorded physics step (``physics_step``: its sequence number is the step's index since the
   simulator started, its stamp names the tool pose it used) is stepped again at that pose, with
   the resets of ``simulator_events`` at the recorded step counts, and its force and torque are
   compared with the recorded ones.

The engine is deterministic (bit-identical on the same kind of processor, whatever the thread
count), so with the same software and model every difference is exactly zero: that proves the
recording intact and its grade reproducible. A session recorded on another kind of processor is
compared within :data:`FORCE_TOLERANCE` instead, and the result says which comparison it made.
A step whose device pose was not recorded (a best-effort sample the recorder missed) falls back
to the recorded tool pose of that stamp; steps missing from the recording (a gap in the sequence
numbers) are stepped at the last known pose and reported, and the comparison is then no longer
exact. The messages the recorder found lost (its loss record:
:func:`msgs_util.session.reading.recorded_losses`) are reported topic by topic.

Exit status: 0 when every recorded step is reproduced, 1 when some differ, 2 when the file cannot
be re-simulated (not a workstation session, an older session format, a model that is not the
recorded one, a recording that starts after the physics did).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Joy
from std_msgs.msg import String

from haptic_bridge.mapping import MAPPING_PARAMETERS, DeviceMapping, StampOrder, check_device_pose
from msgs_util.convert import NS_PER_S, MessageError, StampedCodec
from msgs_util.session import reading
from msgs_util.session.layout import cpu_name
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.building.model import TissueModel, from_bytes
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.tools import TOOL_PARAMETERS, Pose, tool_for_parameters
from soft_tissue_sim.physics.engine import Engine

#: Recorded topics re-simulation reads (matched by their last name component), and those it reads
#: if they are recorded (no buttons, no events: none happened).
TOPICS, OPTIONAL_TOPICS = ('measured_cp', 'tool_pose', 'physics_step'), ('joy', 'simulator_events')
#: Name the attached scene is written under (the attachment's own name comes from the file)
SCENE_COPY = 'scene.yaml'
#: Events of ``simulator_events`` after which the tissue is back at rest.
RESET_EVENTS = ('reset', 'failure')
#: Most physics steps missing from a recording that re-simulation steps through (a larger gap
#: means that the sequence numbers are not the simulator's).
MAX_STEP_GAP = 1_000_000
#: N: the largest force difference that still reproduces a session recorded on another kind of
#: processor, far below what a hand feels or a grade reports.
FORCE_TOLERANCE = 1e-4
#: m: torque differences are bounded by the force tolerance times this lever arm.
TORQUE_ARM = 0.1


@dataclass
class Resimulation:
    """What a re-simulation found (SI units; differences are of recomputed minus recorded).

    steps : physics steps re-run; simulated_s : their simulated time, s; wall_s : time it took, s
    session_s : s of the session the steps span (receive times of the first and last step)
    max_force_diff, rms_force_diff : N, over the steps, of |F_recomputed - F_recorded|
    max_torque_diff : N m, likewise
    identical_steps : steps whose force and torque are bit-identical to the recorded ones
    max_tool_pose_diff : m, largest distance between a mapped and the recorded tool pose
    device_poses, refused_device_poses : device poses read, and those the bridge checks refuse
    poses_from_tool_pose : steps whose device pose is not recorded (the recorded tool pose used)
    unposed_steps : steps with neither pose recorded (stepped at the previous pose)
    missing_steps : steps absent from the recording (gaps in the sequence numbers)
    resets : resets and failures replayed
    model_source : where the model came from (attached to the session, or built from its scene)
    same_processor : re-simulated on the kind of processor that recorded the session
    recorder_lost : topic -> messages the recorder lost of it (gaps in its publishers' sequence
        numbers; topics that lost none are left out); None: the file has no record of them (an
        older recorder)
    problems : what makes the comparison inexact, or parts of the file that could not be read
    """

    file: str
    session_id: str
    model_hash: str
    steps: int = 0
    simulated_s: float = 0.0
    session_s: float = 0.0
    wall_s: float = 0.0
    max_force_diff: float = 0.0
    rms_force_diff: float = 0.0
    max_torque_diff: float = 0.0
    identical_steps: int = 0
    max_tool_pose_diff: float = 0.0
    device_poses: int = 0
    refused_device_poses: int = 0
    poses_from_tool_pose: int = 0
    unposed_steps: int = 0
    missing_steps: int = 0
    resets: int = 0
    model_source: str = ''
    same_processor: bool = True
    recorder_lost: dict[str, int] | None = None
    problems: reading.Problems = field(default_factory=reading.Problems)

    @property
    def exact(self) -> bool:
        """Every recorded step reproduced bit for bit."""
        return (self.steps > 0 and self.identical_steps == self.steps and not self.missing_steps
                and not self.unposed_steps)

    @property
    def reproduced(self) -> bool:
        """Exact, or, on another kind of processor, every step within :data:`FORCE_TOLERANCE`."""
        return self.exact or (not self.same_processor and self.steps > 0
                              and not self.missing_steps and not self.unposed_steps
                              and self.max_force_diff <= FORCE_TOLERANCE
                              and self.max_torque_diff <= FORCE_TOLERANCE * TORQUE_ARM)

    @property
    def comparison(self) -> str:
        """Which comparison decides :attr:`reproduced`, in words."""
        if self.same_processor:
            return 'bit for bit (recorded on this kind of processor)'
        return (f'within {FORCE_TOLERANCE:g} N (recorded on another kind of processor, whose '
                'floating-point results may differ in the last bits)')

    @property
    def realtime_factor(self) -> float:
        """Seconds of the session re-simulated per second (5: a 10-minute session in 2)."""
        return self.session_s / self.wall_s if self.wall_s > 0 else math.inf


@dataclass
class _Recorded:
    """The arrays of a session that re-simulation needs, in receive order."""
    mapped_poses: dict[int, np.ndarray]             # device stamp ns -> (7,) mapped pose
    recorded_poses: dict[int, np.ndarray]           # tool_pose stamp ns -> (7,) pose
    steps: list[tuple[int, int, np.ndarray]]        # (sequence, stamp ns, (6,) force torque)
    span: list[int]                                 # receive times ns of the first, last step
    resets: list[int]                               # step counts at which the tissue was reset


def scene_file(summary: reading.Summary, session: dict[str, str], folder: Path) -> Path:
    """The session's scene: the recorded scene path if its content is still what was recorded,
    else the attached copy written into ``folder`` as :data:`SCENE_COPY` (InputError if the
    session has neither)."""
    recorded = Path(session.get('scene_path') or '')
    if session.get('scene_path') and recorded.is_file() and \
            hashlib.sha256(recorded.read_bytes()).hexdigest() == session.get('scene_sha256'):
        return recorded
    name = session.get('scene_attachment', '')
    data = reading.attachment_named(summary, name)
    if data is not None:
        path = folder / SCENE_COPY
        path.write_bytes(data)
        return path
    raise InputError(f'{summary.path}: the scene of the session is neither at its recorded path '
                     f'({session.get("scene_path") or "none"}) with the recorded content nor '
                     'attached: give it with --scene')


def session_model(summary: reading.Summary, session: dict[str, str], model_hash: str,
                  scene: str | Path | None = None) -> tuple[TissueModel, str]:
    """The model the session simulated and where it came from: built from ``scene`` if given,
    else the attached model, else built from the session's scene (files recorded before models
    were attached); InputError if it is not the recorded model."""
    data = None if scene else reading.attachment_named(summary, session.get('model_attachment'))
    if data is not None:
        model = from_bytes(data, f'{summary.path}: attachment {session["model_attachment"]}')
        source = 'attached to the session'
    else:
        with tempfile.TemporaryDirectory(prefix='resimulate_') as folder:
            model = model_for_scene(Path(scene) if scene else
                                    scene_file(summary, session, Path(folder)))
        source = 'built from the scene'
    if model.hash != model_hash:
        raise InputError(
            f'{summary.path}: recorded with model {model_hash[:12] or "(none)"} (software '
            f'{session.get("software_version", "unknown")}); the model {source} is '
            f'{model.hash[:12]}, so a re-simulation would not be the session')
    return model, source


def _read(summary: reading.Summary, mapping: DeviceMapping, bridge: dict[str, Any],
          on_problem: Callable[[str], None], result: Resimulation) -> _Recorded:
    """One pass over the recording: device poses mapped as the bridge did, tool poses, steps,
    resets. A message that does not decode is skipped and counted (one problem per topic)."""
    channels = reading.topic_channels(summary, TOPICS, OPTIONAL_TOPICS)
    topic_of = {channel.id: name for name, channel in channels.items()}
    device_frame, clutch_button = bridge['device_frame'], bridge['clutch_button']
    # decoded by offsets in the frames the workstation uses (any other through rclpy)
    device_poses = StampedCodec(PoseStamped, device_frame)
    tool_poses = StampedCodec(PoseStamped, bridge['scene_frame'])
    wrenches = StampedCodec(WrenchStamped, bridge['scene_frame'])
    stamp_order = StampOrder(round(bridge['pose_timeout'] * NS_PER_S))
    clutch = False
    undecodable: Counter[str] = Counter()
    recorded = _Recorded({}, {}, [], [math.inf, -math.inf], [])
    for message in reading.iter_messages(summary, topic_of, on_problem):
        topic = topic_of[message.channel_id]
        try:
            if topic == 'measured_cp':
                result.device_poses += 1
                pose, stamp, frame = device_poses.decode(message.data)
                unit, _ = check_device_pose(pose[:3], pose[3:], frame, device_frame)
                if unit is None or not stamp_order.accept(stamp, message.log_time):
                    result.refused_device_poses += 1
                    continue
                tool = mapping.update(pose[:3], unit, clutch)
                recorded.mapped_poses[stamp] = np.concatenate([tool.position, tool.quaternion])
            elif topic == 'joy':
                buttons = deserialize_message(message.data, Joy).buttons
                if 0 <= clutch_button < len(buttons):
                    clutch = bool(buttons[clutch_button])
            elif topic == 'tool_pose':
                pose, stamp, _ = tool_poses.decode(message.data)
                recorded.recorded_poses[stamp] = pose
            elif topic == 'physics_step':
                wrench, stamp, _ = wrenches.decode(message.data)
                recorded.steps.append((message.sequence, stamp, wrench))
                recorded.span = [min(recorded.span[0], message.log_time),
                                 max(recorded.span[1], message.log_time)]
            else:
                event = json.loads(deserialize_message(message.data, String).data)
                if event.get('event') in RESET_EVENTS:
                    recorded.resets.append(int(event['steps']))
        except (MessageError, RuntimeError, ValueError, KeyError, TypeError, AttributeError):
            undecodable[topic] += 1
    for topic, count in sorted(undecodable.items()):
        on_problem(f'{count} {topic} messages do not decode: skipped')
    # reliable and in order: a step number that does not grow is a new simulator run
    for (before, _, _), (after, _, _) in zip(recorded.steps, recorded.steps[1:]):
        if after <= before:
            raise InputError(f'{summary.path}: physics step {after} follows step {before}: the '
                             'simulator restarted during the recording, and a re-simulation '
                             'covers one run')
    return recorded


def _check_bridge(bridge: dict[str, Any]) -> None:
    """ValueError unless the recorded bridge parameters that :func:`_read` uses besides the
    mapping have their types: frames strings, the clutch button an int, pose_timeout a positive
    number of s that nanoseconds hold."""
    for name in ('device_frame', 'scene_frame'):
        if not isinstance(bridge[name], str):
            raise ValueError(f'{name} {bridge[name]!r} is not a string')
    if type(bridge['clutch_button']) is not int:
        raise ValueError(f'clutch_button {bridge["clutch_button"]!r} is not an integer')
    timeout = bridge['pose_timeout']
    if type(timeout) not in (int, float) or not 0 < timeout < 2 ** 63 / NS_PER_S:
        raise ValueError(f'pose_timeout {timeout!r} is not a positive number of s')


def resimulate(path: str | Path, scene: str | Path | None = None) -> Resimulation:
    """Re-run the session of ``path`` (module docstring); InputError if it cannot be."""
    summary = reading.read_summary(path)
    session = reading.session_metadata(summary)
    simulator = reading.recorded_parameters(summary, 'simulator')
    bridge = reading.recorded_parameters(summary, 'haptic_bridge')
    missing = [n for n in (*MAPPING_PARAMETERS, 'device_frame', 'scene_frame', 'clutch_button',
                           'pose_timeout')
               if n not in bridge] + [n for n in ('integrator', 'dt', *TOOL_PARAMETERS)
                                      if n not in simulator]
    if missing:
        raise reading.RecordingFileError(f'{summary.path}: the recorded parameters lack '
                                         f'{", ".join(missing)}')
    try:
        _check_bridge(bridge)
        mapping = DeviceMapping.from_parameters(bridge)
        tool = tool_for_parameters(simulator)
    except (TypeError, ValueError) as exc:
        raise reading.RecordingFileError(f'{summary.path}: the recorded parameters are not '
                                         f'valid: {exc}') from None
    result = Resimulation(str(summary.path), session.get('session_id', ''),
                          session.get('model_hash') or simulator.get('model_hash', ''))
    on_problem = result.problems
    losses = reading.recorded_losses(summary, on_problem)
    if losses is not None:
        result.recorder_lost = {topic: loss.lost for topic, loss in sorted(losses.items())
                                if loss.lost}
        for topic, lost in result.recorder_lost.items():
            on_problem(f'{lost} messages of {topic} lost by the recorder (gaps in its '
                       "publishers' sequence numbers)")

    simulated = simulator.get('model_hash')
    if simulated and result.model_hash and simulated != result.model_hash:
        raise InputError(f'{summary.path}: the session names model {result.model_hash[:12]}, '
                         f'its simulator model {simulated[:12]}: not one session')
    model, result.model_source = session_model(summary, session, result.model_hash, scene)
    result.same_processor = session.get('cpu') == cpu_name()
    try:
        engine = Engine(model, tool, simulator['integrator'], float(simulator['dt']))
    except (TypeError, ValueError) as exc:
        raise reading.RecordingFileError(f'{summary.path}: the recorded simulator parameters '
                                         f'are not valid: {exc}') from None
    recorded = _read(summary, mapping, bridge, on_problem, result)
    if not recorded.steps:
        raise InputError(f'{summary.path}: no physics step is recorded (the tool never moved, or '
                         'the recording holds no physics_step)')
    first = recorded.steps[0][0]
    if first != 1:
        raise InputError(f'{summary.path}: the recording starts at physics step {first}: the '
                         'recorder started after the physics, so the tissue state at its start '
                         'is unknown and the session cannot be re-simulated')
    for stamp, pose in recorded.recorded_poses.items():
        mapped = recorded.mapped_poses.get(stamp)
        if mapped is not None:
            result.max_tool_pose_diff = max(result.max_tool_pose_diff,
                                            float(np.linalg.norm(mapped[:3] - pose[:3])))
    resets = sorted(recorded.resets)
    squares, done, pose = 0.0, 0, None
    start = time.perf_counter()
    if recorded.steps[-1][0] > MAX_STEP_GAP + len(recorded.steps):
        raise InputError(f'{summary.path}: physics step {recorded.steps[-1][0]} of '
                         f'{len(recorded.steps)} recorded: the sequence numbers are not those '
                         'of the simulator')
    for sequence, stamp, wrench in recorded.steps:
        while done < sequence:
            while resets and resets[0] <= done:
                engine.reset()
                result.resets += 1
                resets.pop(0)
            if done + 1 < sequence:                 # a step the recorder did not keep
                result.missing_steps += 1
            else:
                values = recorded.mapped_poses.get(stamp)
                if values is None:
                    values = recorded.recorded_poses.get(stamp)
                    result.poses_from_tool_pose += values is not None
                if values is None:
                    result.unposed_steps += 1
                else:
                    pose = Pose(values[:3], values[3:])
            if pose is None:
                raise InputError(f'{summary.path}: no pose is recorded for the first steps')
            step = engine.step(pose)
            done += 1
        difference = np.concatenate([step.force, step.torque]) - wrench
        result.identical_steps += not difference.any()
        force_diff = float(np.linalg.norm(difference[:3]))
        squares += force_diff ** 2
        result.max_force_diff = max(result.max_force_diff, force_diff)
        result.max_torque_diff = max(result.max_torque_diff,
                                     float(np.linalg.norm(difference[3:])))
        result.steps += 1
    result.wall_s = time.perf_counter() - start
    result.simulated_s = done * engine.dt
    result.session_s = (recorded.span[1] - recorded.span[0]) / NS_PER_S
    result.rms_force_diff = math.sqrt(squares / result.steps)
    if result.unposed_steps:
        on_problem(f'{result.unposed_steps} physics steps used poses that are not recorded '
                   '(neither the device pose nor the tool pose of their stamp): stepped at the '
                   'previous pose')
    if result.missing_steps:
        on_problem(f'{result.missing_steps} physics steps are not in the recording (gaps in the '
                   'sequence numbers): stepped at the last known pose, so what follows them is '
                   'not compared exactly')
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('file', type=Path, help='session file (.mcap)')
    parser.add_argument('--scene', type=Path,
                        help='scene YAML to use instead of the recorded one (its model must be '
                             'the recorded model)')
    parser.add_argument('--json', action='store_true', help='print the result as JSON')


def run(args: argparse.Namespace) -> int:
    result = resimulate(args.file, args.scene)
    if args.json:
        print(json.dumps(asdict(result) | {'exact': result.exact, 'reproduced': result.reproduced,
                                          'comparison': result.comparison,
                                          'realtime_factor': result.realtime_factor}, indent=2))
    else:
        for problem in result.problems:
            print(f'resimulate: {problem}', file=sys.stderr)
        print(f'{result.file}: session {result.session_id}, model {result.model_hash[:12]} '
              f'({result.model_source})')
        print(f'  {result.steps} physics steps ({result.simulated_s:.3f} s simulated, '
              f'{result.session_s:.3f} s of session) in {result.wall_s:.2f} s: '
              f'{result.realtime_factor:.1f}x real time')
        print(f'  feedback difference: max {result.max_force_diff:.3g} N, RMS '
              f'{result.rms_force_diff:.3g} N, torque max {result.max_torque_diff:.3g} N m; '
              f'{result.identical_steps} of {result.steps} steps identical')
        print(f'  tool poses: {result.device_poses} device poses mapped '
              f'({result.refused_device_poses} refused), largest difference from the recorded '
              f'tool pose {result.max_tool_pose_diff:.3g} m')
        print('  messages lost by the recorder: ' + (
            'not recorded (an older recorder)' if result.recorder_lost is None else
            ', '.join(f'{n} of {t}' for t, n in result.recorder_lost.items()) or 'none'))
        if result.exact:
            print('  exact: the recording reproduces its forces bit for bit')
        elif result.reproduced:
            print(f'  reproduced {result.comparison}')
        else:
            print(f'  NOT reproduced ({result.comparison}): the recomputed forces differ from '
                  'the recorded ones')
    return 0 if result.reproduced else 1
