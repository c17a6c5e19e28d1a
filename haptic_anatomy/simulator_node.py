"""The ``simulator`` node: the soft-tissue engine in real time, driven by the tool pose.

The ROS adapter of :mod:`soft_tissue_sim.physics.engine` (which imports no ROS): it loads a scene
(``model_for_scene``, cached by content hash), builds the :class:`~.engine.Engine` and runs it in
its own thread at ``physics_rate``, one step of ``dt`` per period, from the first tool pose on.
Threading, scheduling and the multirate answer: docs/workstation.md, "The simulator".

Topics (relative names; QoS from :mod:`msgs_util.nodes`; frame = the scene's ``frame_id``):

- in  ``tool_pose`` (geometry_msgs/PoseStamped, m; best effort, depth 1): the tool's reference
  point. A pose in another frame, with NaN/Inf, a zero quaternion or more than 1 km from the
  origin (:class:`~.tools.Pose`) is ignored (counted, warned); an empty frame id is the scene's.
- out ``feedback_wrench`` (geometry_msgs/WrenchStamped, N and N m; best effort): the force of the
  tissue on the tool, on every tool pose, at once, from the last step's linear contact model
  (:meth:`~.engine.LinearContactModel.wrench_at`) at the new pose, stamped like the pose.
- out ``physics_step`` (WrenchStamped; ``RECORD_QOS``): the feedback of each step, stamped like
  the pose it used; its publisher's sequence number is the step's index from 1.
- out ``simulator_events`` (std_msgs/String; ``EVENT_LOG_QOS``): ``{"event": E, "steps": N}`` for
  E in ``reset``, ``failure``, ``pause``, ``resume``; ``reset`` and ``failure`` rest the tissue.
- out ``particles`` (sensor_msgs/PointCloud2: x y z float32 m, organ_id uint16, contact uint8) at
  ``particles_rate`` and ``organ_surfaces`` (visualization_msgs/MarkerArray, one TRIANGLE_LIST per
  organ) at ``surfaces_rate``, from the physics thread; ``rest_particles``, ``rest_surfaces`` and
  ``hard_tissue`` once, latched.
- out ``/diagnostics`` at ``diagnostics_rate``: rate, step time, real-time factor, overruns,
  contacts, force, contact time per organ, resting, model hash, scene path; WARN when the physics
  cannot keep up, ERROR after a failed step.

Parameters (read only; ``ros2 param describe /simulator NAME``; ``config/simulator.yaml``); set by
the node for the recorder: ``scene_path`` (absolute) and ``model_hash``.

Services (std_srvs/Trigger): ``~/reset`` (tissue back to rest, time 0), ``~/pause`` (a step under
way ends, then the physics stops; poses are still answered by the frozen contact model),
``~/resume`` (the tool's motion while paused is swept in the next step).

Never crashes on bad input: a step that raises or goes non-finite resets the tissue to rest
(logged, counted, diagnostics ERROR) and the loop goes on.
"""
from __future__ import annotations

import json
import math
import os
import threading
import time
import traceback
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msgs_util.convert import MarkerArrayEncoder, StampedCodec, point_cloud
from msgs_util.nodes import (EVENT_LOG_QOS, EVENT_QOS, LATCHED_QOS, RECORD_QOS, STREAM_QOS,
                             WARN_PERIOD_S, Intake, declare, run_node)
from msgs_util.session.layout import MAX_CONTACT_GAP_S
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.tools import DEFAULT_TOOL_RADIUS, Pose, tool_for_parameters
from soft_tissue_sim.physics.engine import DT_RANGE, Engine
from soft_tissue_sim.physics.integrators import DEFAULT_INTEGRATOR, INTEGRATORS
from soft_tissue_sim.resources import default_scene

#: Colour of hard tissue (bone) in ``hard_tissue``.
BONE_COLOR = (0.9, 0.88, 0.8)
#: Real-time factor below which the physics is reported as not keeping up.
KEEP_UP_FRACTION = 0.95


class _Stats:
    """Counters of the physics thread, read by the diagnostics (guard with ``lock``)."""

    def __init__(self, organs: int) -> None:
        self.lock = threading.Lock()
        self.steps = 0                  # physics steps done
        self.simulated = 0.0            # s of simulated time
        self.step_time = 0.0            # s of wall time spent in steps (sum)
        self.step_time_max = 0.0        # s, longest step since the last diagnostics
        self.overruns = 0               # steps that started after their deadline
        self.failures = 0               # steps that raised or went non-finite
        self.contact_time = np.zeros(organs)    # wall s with particles of each organ held
        self.contacts = 0               # particles held in the last step
        self.force = 0.0                # N, |F| of the last step
        self.started = math.nan         # monotonic s the loop started


class Simulator(Node):
    """The engine in a physics thread, tool pose in, feedback and tissue state out (module doc)."""

    engine: Engine
    physics_rate: float             # Hz, physics steps per wall second
    physics_nice: int               # nice value of the physics thread
    frame_id: str
    scene_path: Path
    model_hash: str
    poses: int                      # tool poses received

    def __init__(self, **node_options) -> None:
        """node_options : passed to rclpy's Node (e.g. context, parameter_overrides)."""
        super().__init__('simulator', **node_options)
        scene = declare(self, 'scene', '', 'scene YAML file (empty: the package default scene)')
        integrator = declare(self, 'integrator', DEFAULT_INTEGRATOR,
                             'time integrator: ' + ' or '.join(sorted(INTEGRATORS)))
        dt = declare(self, 'dt', 1e-3, 'physics time step', low=DT_RANGE[0], high=DT_RANGE[1],
                     unit='s')
        self.physics_rate = declare(self, 'physics_rate', 1000.0,
                                    'physics steps per second of wall time (dt each)',
                                    low=1.0, high=10000.0, unit='Hz')
        self.physics_nice = declare(self, 'physics_nice', 10,
                                    'nice value of the physics thread (Linux): it yields the CPU '
                                    'to the pose answers and the other haptic-rate processes',
                                    low=0, high=19)
        shape = declare(self, 'tool_shape', 'sphere', 'tool shape: sphere, capsule or mesh')
        radius = declare(self, 'tool_radius', DEFAULT_TOOL_RADIUS, 'sphere or capsule radius',
                         low=1e-4, high=0.1, unit='m')
        length = declare(self, 'tool_length', 0.02, 'capsule length (shaft, +z of the tool)',
                         low=0.0, high=0.5, unit='m')
        mesh = declare(self, 'tool_mesh', '', 'closed tool mesh file, tool frame (shape mesh)')
        mesh_units = declare(self, 'tool_mesh_units', 'm', 'units of tool_mesh: m, cm or mm')
        particles_rate = declare(self, 'particles_rate', 60.0, 'rate of particles (0: none)',
                                 low=0.0, high=1000.0, unit='Hz')
        surfaces_rate = declare(self, 'surfaces_rate', 20.0,
                                'rate of organ_surfaces (0: none)', low=0.0, high=1000.0,
                                unit='Hz')
        diagnostics_rate = declare(self, 'diagnostics_rate', 1.0,
                                   'rate of /diagnostics (0: none)', low=0.0, high=100.0,
                                   unit='Hz')

        tool = tool_for_parameters({'tool_shape': shape, 'tool_radius': radius,
                                    'tool_length': length, 'tool_mesh': mesh,
                                    'tool_mesh_units': mesh_units}, self.get_name())
        self.scene_path = Path(scene).resolve() if scene else default_scene()
        model = model_for_scene(self.scene_path)
        self.engine = Engine(model, tool, integrator, dt)
        self.model_hash = model.hash
        self.frame_id = model.frame_id
        for name, value, text in (
                ('scene_path', str(self.scene_path), 'scene file loaded (set by the node)'),
                ('model_hash', self.model_hash, 'content hash of the model (set by the node)')):
            self.declare_parameter(name, value, ParameterDescriptor(
                name=name, description=text, read_only=True), ignore_override=True)

        self._organ_of = model.particle_organ
        self._organ_names = [organ.name for organ in model.organs]
        self.poses = 0
        self._pose_intake = Intake(self, 'tool pose', 'ignored')
        self._pose: Pose | None = None           # latest accepted tool pose
        self._stamp = 0                          # ns, its stamp
        self._steps = 0                          # physics_step messages published
        self._step_stamp = 0                     # ns, stamp of the last step's pose
        self._held = np.zeros(0, np.int64)       # (c,) particles held in the last step
        self._paused = False
        self._stats = _Stats(len(model.organs))
        self._failures_reported = 0              # failed steps at the last diagnostics
        self._integrator = integrator
        self._engine_lock = threading.Lock()     # engine.step / engine.reset
        self._answer_lock = threading.Lock()     # latest pose + feedback publication, in order
        self._stop = threading.Event()

        # CDR bytes in and out of the haptic-rate topics (msgs_util.convert.StampedCodec)
        self._tool_pose = StampedCodec(PoseStamped, self.frame_id)
        self._wrench = StampedCodec(WrenchStamped, self.frame_id)
        self._feedback_pub = self.create_publisher(WrenchStamped, 'feedback_wrench', STREAM_QOS)
        self._step_pub = self.create_publisher(WrenchStamped, 'physics_step', RECORD_QOS)
        self._events_pub = self.create_publisher(String, 'simulator_events', EVENT_LOG_QOS)
        self._cloud_pub = self.create_publisher(PointCloud2, 'particles', STREAM_QOS)
        self._surfaces_pub = self.create_publisher(MarkerArray, 'organ_surfaces', STREAM_QOS)
        self._surfaces = MarkerArrayEncoder(
            model.surface_triangles, model.triangle_offsets,
            np.array([organ.color for organ in model.organs]), self._organ_names, self.frame_id)
        self._visuals = [(self._publish_particles, _period(particles_rate)),
                         (self._publish_surfaces, _period(surfaces_rate))]
        self._publish_static()
        self.create_subscription(PoseStamped, 'tool_pose', self._on_pose, STREAM_QOS, raw=True)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_service(Trigger, '~/resume', self._on_resume)
        if diagnostics_rate > 0:
            self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                          EVENT_QOS)
            self._window = (time.monotonic(), 0, 0.0, 0.0)   # wall s, steps, simulated, time
            self.create_timer(1.0 / diagnostics_rate, self._on_diagnostics)
        self._thread = threading.Thread(target=self._physics_loop, name='physics', daemon=True)
        self._thread.start()
        self.get_logger().info(
            f'{model.scene_name or self.scene_path.name}: {model.n_particles} particles, '
            f'{len(model.organs)} organs, model {self.model_hash[:12]}; {integrator} dt {dt} s at '
            f'{self.physics_rate:g} Hz; tool {shape} r {radius} m; frame {self.frame_id!r}')
        if abs(dt * self.physics_rate - 1.0) > 1e-9:
            self.get_logger().warning(
                f'dt x physics_rate = {dt * self.physics_rate:g}: the tissue moves '
                f'{dt * self.physics_rate:g} times as fast as real time (if the physics keeps up)')

    @property
    def refused_poses(self) -> int:
        """Tool poses ignored (message, frame, NaN/Inf, quaternion)."""
        return self._pose_intake.refused

    # --- tool poses (executor thread) ------------------------------------------------------------

    def _on_pose(self, data: bytes) -> None:
        self.poses += 1
        decoded = self._pose_intake.decode(self._tool_pose, data)
        if decoded is None:
            return
        values, stamp, frame = decoded
        try:
            pose = Pose(values[:3], values[3:])
        except InputError as exc:
            self._pose_intake.refuse(str(exc).removeprefix('tool pose '), 'values')
            return
        if not frame:
            self._pose_intake.empty_frame(self.frame_id)
        with self._answer_lock:
            self._pose, self._stamp = pose, stamp
            self._answer()

    def _answer(self) -> None:
        """Publish the feedback at the latest pose (hold ``_answer_lock``)."""
        wrench = self.engine.contact_model().wrench_at(self._pose.position)
        self._feedback_pub.publish(self._wrench.encode(self._stamp, wrench))

    # --- the physics thread ----------------------------------------------------------------------

    def _physics_loop(self) -> None:
        """Steps on absolute deadlines, one every 1 / physics_rate s; a step that starts late
        (the previous one overran) counts as an overrun and starts at once, and the schedule
        restarts from there: missed periods are not made up in a burst."""
        period, stats = 1.0 / self.physics_rate, self._stats
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.physics_nice)
        except (AttributeError, OSError) as exc:    # not Linux, or not allowed
            self.get_logger().warning(f'physics thread priority unchanged: {exc}')
        deadline = last_step = stats.started = time.monotonic()
        visuals = [[publish, interval, deadline] for publish, interval in self._visuals if interval]
        while not self._stop.is_set():
            wait = deadline - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                break
            try:
                self._step(last_step)
                last_step = time.monotonic()
                for visual in visuals:               # [publish, interval, due]
                    if last_step >= visual[2]:
                        visual[2] = max(visual[2] + visual[1], last_step)
                        visual[0]()
            except Exception:   # a bug must not stop the physics: log it and go on
                self.get_logger().error(f'physics loop: {traceback.format_exc()}',
                                        throttle_duration_sec=WARN_PERIOD_S)
            deadline += period
            if time.monotonic() > deadline:
                if not self._paused:
                    with stats.lock:
                        stats.overruns += 1
                deadline = time.monotonic()

    def _step(self, last_step: float) -> None:
        """One engine step at the latest tool pose, then its feedback (physics thread); none
        while paused or before the first tool pose."""
        engine, stats = self.engine, self._stats
        with self._engine_lock:      # pause takes it too: no step starts after pause returned
            with self._answer_lock:
                pose, stamp = self._pose, self._stamp
            if self._paused or pose is None:
                return
            start = time.perf_counter()
            try:
                result = engine.step(pose)
                failure = None if np.isfinite(result.force).all() and not engine.diverged \
                    else 'the tissue diverged (a particle non-finite or beyond 1 km)'
            except Exception:   # an engine bug must not end the node: log it, start afresh
                failure = traceback.format_exc()
            if failure is None:
                self._steps += 1
                self._step_pub.publish(self._wrench.encode(stamp,
                                                           (*result.force, *result.torque)))
                self._step_stamp = stamp
                self._held = result.contacts
            else:
                engine.reset()
                self._held = self._held[:0]
                self._publish_event('failure')
            elapsed = time.perf_counter() - start
        if failure is not None:
            self.get_logger().error(f'physics step failed, tissue reset to rest: {failure}',
                                    throttle_duration_sec=WARN_PERIOD_S)
        with stats.lock:
            stats.steps += 1
            stats.simulated += engine.dt
            stats.step_time += elapsed
            stats.step_time_max = max(stats.step_time_max, elapsed)
            if failure is not None:
                stats.failures += 1
                stats.contacts, stats.force = 0, 0.0
                return
            stats.contacts = len(result.contacts)
            stats.force = float(np.linalg.norm(result.force))
            if stats.contacts:
                held = np.bincount(self._organ_of[result.contacts],
                                   minlength=len(stats.contact_time)) > 0
                stats.contact_time[held] += min(time.monotonic() - last_step, MAX_CONTACT_GAP_S)

    def _publish_event(self, event: str) -> None:
        """One ``simulator_events`` message (hold ``_engine_lock``: the step count is exact)."""
        self._events_pub.publish(String(data=json.dumps({'event': event, 'steps': self._steps})))

    def _publish_particles(self) -> None:
        with self._engine_lock:     # not half reset
            held = np.zeros(len(self._organ_of), bool)
            held[self._held] = True
            cloud = point_cloud(self.engine.positions, self._organ_of,
                                self._step_stamp if self._steps else
                                self.get_clock().now().nanoseconds, self.frame_id, held)
        self._cloud_pub.publish(cloud)

    def _publish_surfaces(self) -> None:
        with self._engine_lock:
            surfaces = self._surfaces.encode(self.engine.positions,
                                             self.get_clock().now().nanoseconds)
        self._surfaces_pub.publish(surfaces)

    def _publish_static(self) -> None:
        """The rest surfaces and the hard tissue, once, on latched topics."""
        model, stamp = self.engine.model, self.get_clock().now().nanoseconds
        self._rest_particles_pub = self.create_publisher(PointCloud2, 'rest_particles',
                                                         LATCHED_QOS)
        self._rest_particles_pub.publish(point_cloud(model.rest_positions, self._organ_of, stamp,
                                                     self.frame_id))
        self._rest_pub = self.create_publisher(MarkerArray, 'rest_surfaces', LATCHED_QOS)
        self._rest_pub.publish(self._surfaces.encode(model.rest_positions, stamp))
        if model.hard_names:
            hard = MarkerArrayEncoder(model.hard_triangles, model.hard_triangle_offsets,
                                      np.array([BONE_COLOR] * len(model.hard_names)),
                                      model.hard_names, self.frame_id)
            self._hard_pub = self.create_publisher(MarkerArray, 'hard_tissue', LATCHED_QOS)
            self._hard_pub.publish(hard.encode(model.hard_vertices, stamp))

    # --- services --------------------------------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._engine_lock:
            self.engine.reset()
            self._held = self._held[:0]
            self._publish_event('reset')
        self.get_logger().info('reset: tissue back to rest')
        response.success, response.message = True, 'tissue back to rest, time 0'
        return response

    def _on_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = True
        response.message = 'was paused' if self._paused else 'paused: the tissue is frozen'
        with self._engine_lock:      # a step under way ends first
            if not self._paused:
                self._publish_event('pause')
            self._paused = True
        self.get_logger().info('paused')
        return response

    def _on_resume(self, request: Trigger.Request,
                   response: Trigger.Response) -> Trigger.Response:
        response.success = True
        response.message = 'resumed' if self._paused else 'was running'
        with self._engine_lock:
            if self._paused:
                self._publish_event('resume')
            self._paused = False
        self.get_logger().info('resumed')
        return response

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def tool_pose(self) -> Pose | None:
        """The latest accepted tool pose (scene frame), None before the first."""
        return self._pose

    # --- diagnostics -----------------------------------------------------------------------------

    def _on_diagnostics(self) -> None:
        stats, now = self._stats, time.monotonic()
        with stats.lock:
            steps, simulated, step_time = stats.steps, stats.simulated, stats.step_time
            step_max, stats.step_time_max = stats.step_time_max, 0.0
            overruns, failures = stats.overruns, stats.failures
            contacts, force = stats.contacts, stats.force
            contact_time = stats.contact_time.copy()
        t0, steps0, simulated0, step_time0 = self._window
        self._window = (now, steps, simulated, step_time)
        wall, window_steps = max(now - t0, 1e-9), steps - steps0
        rate = window_steps / wall
        factor = (simulated - simulated0) / wall
        status = DiagnosticStatus(name=f'{self.get_name()}: physics', hardware_id=self.model_hash)
        if failures > self._failures_reported:
            status.level, status.message = DiagnosticStatus.ERROR, 'physics step failed: reset'
        elif self._paused:
            status.level, status.message = DiagnosticStatus.OK, 'paused'
        elif self._pose is None:
            status.level = DiagnosticStatus.OK
            status.message = 'waiting for the first tool pose (the tissue rests)'
        elif factor < KEEP_UP_FRACTION:
            status.level = DiagnosticStatus.WARN
            status.message = (f'physics cannot keep up: {rate:.0f} of {self.physics_rate:g} Hz, '
                              f'real-time factor {factor:.2f}; force between steps from the '
                              f'linear contact model')
        else:
            status.level, status.message = DiagnosticStatus.OK, 'running'
        self._failures_reported = failures
        values = {
            'physics_rate_hz': f'{rate:.1f}', 'target_rate_hz': f'{self.physics_rate:g}',
            'real_time_factor': f'{factor:.3f}',
            'step_time_mean_ms': f'{(step_time - step_time0) / max(window_steps, 1) * 1e3:.3f}',
            'step_time_max_ms': f'{step_max * 1e3:.3f}',
            'steps': steps, 'simulated_time_s': f'{simulated:.4f}',
            'running_time_s': f'{now - stats.started:.4f}', 'overruns': overruns,
            'failed_steps': failures, 'paused': self._paused,
            'tissue_resting': self.engine.resting, 'contacts': contacts,
            'force_N': f'{force:.4f}', 'tool_poses': self.poses,
            'refused_tool_poses': self.refused_poses,
            'integrator': self._integrator, 'dt_s': self.engine.dt,
            'particles': self.engine.model.n_particles, 'model_hash': self.model_hash,
            'scene_path': str(self.scene_path),
        }
        values.update({f'contact_time_s/{name}': f'{t:.4f}'
                       for name, t in zip(self._organ_names, contact_time)})
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    # --- shutdown --------------------------------------------------------------------------------

    def stop_physics(self) -> None:
        """Stop and join the physics thread (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()

    def before_shutdown(self) -> None:
        """Called by :func:`msgs_util.nodes.run_node`: stop the physics, answer with zero."""
        self.stop_physics()
        with self._answer_lock:
            if self._pose is not None:
                self._feedback_pub.publish(self._wrench.encode(self._stamp, (0.0,) * 6))

    def destroy_node(self) -> None:
        self.stop_physics()
        super().destroy_node()


def _period(rate: float) -> float:
    """s between two publications at ``rate`` Hz (0: never)."""
    return 1.0 / rate if rate > 0 else 0.0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``simulator`` (:func:`msgs_util.nodes.run_node`)."""
    return run_node(Simulator, argv, description=__doc__.splitlines()[0],
                    params_file='simulator.yaml')


if __name__ == '__main__':
    raise SystemExit(main())
