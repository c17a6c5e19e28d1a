"""``session_recorder``: records the workstation's topics into one MCAP session file.

The file is laid out as rosbag2 records it (:mod:`.recording`); ``ros2 bag info/play``, Foxglove
and ``rosbags`` read it. Each topic of ``topics`` is subscribed as soon as a publisher appears
(topics that appear later are picked up; the type comes from the graph), with the QoS rosbag2
would request (reliable if every publisher offers it, but for the ``best_effort_topics``;
transient local likewise). Messages are taken raw, never re-serialised: log time = the
middleware's receive time, publish time = the source time, sequence = the publisher's sequence
number. ``rate_limits`` thin a topic (the particles) by
dropping messages (a limit of a topic that is not recorded is ignored, with a warning).

Reader history: ``history_depth`` (3000) messages a topic (at least the depth of
:data:`msgs_util.nodes.RECORD_QOS`, 1000, for a transient-local one, whose backlog arrives at
once): after a stall of the recorder a reliable publisher resends its whole history at once, and
the Python thread may lag behind the middleware's. Lost messages (jumps in a publisher's sequence
numbers, :mod:`msgs_util.session.losses`: publishers that keep too little history, best-effort
streams, a reader history that overflowed) are warned about (throttled), logged at close and
stored in a ``haptic_anatomy_losses`` metadata record, after each chunk that follows a new loss
and at close. Figures: docs/sessions.md, "Losses".
The subscriptions live on a second node, ``<name>_io``, that no executor spins (the EventsExecutor
cannot deliver the message info): a timer drains them every ``poll_period`` (50 ms) with
``take_message`` and writes the batch in receive-time order; the times come from the middleware,
not from when the batch is taken. Reasons and CPU figures: docs/workstation.md.

Each file starts with a ``haptic_anatomy_session`` metadata record (session id, scene path and
hash, model hash, the recorder's parameters, software version, ``session_format``), the scene
file and its model (``model.npz``, from the model cache) as attachments. The parameters of the
nodes of ``parameter_nodes`` (the simulator and the bridge: what re-simulation needs) follow, one
metadata record ``parameters:<node>`` each (name -> JSON value), fetched through the node's
parameter services as soon as they appear. SIGINT/SIGTERM close the file properly; after SIGKILL
or power loss everything up to the last chunk (``chunk_period``, 1 s) is on disk and
``haptic-anatomy recover`` completes it. A failed write (disk full, file-size limit), from the
file's first bytes on, stops the recording with an error in the log, leaves a valid file (where
the summary still fits) and ends the node with exit status 1.

``session_recorder --ros-args --params-file config/recorder.yaml [-p scene_path:=...]``
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import rclpy
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.client import Client
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription

from haptic_bridge.checks import check_choice
from msgs_util.convert import NS_PER_S
from msgs_util.nodes import RECORD_QOS, WARN_PERIOD_S, ParameterError, declare, run_node
from msgs_util.qos import profile_dict
from msgs_util.session.definitions import DefinitionError, message_class
from msgs_util.session.layout import (LOSSES_METADATA, MODEL_ATTACHMENT, MODEL_MEDIA_TYPE,
                                      PARAMETERS_METADATA, SESSION_FORMAT, SESSION_METADATA,
                                      WORKSTATION_NODES, WORKSTATION_TOPICS, cpu_name)
from msgs_util.session.losses import TopicLosses, record as losses_record
from msgs_util.session.qos_yaml import qos_profiles_yaml
from msgs_util.session.recording import COMPRESSIONS, RecordingStopped, SessionWriter
from soft_tissue_sim import __version__
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.errors import InputError


@dataclass
class _Tap:
    """One recorded topic."""
    topic: str
    msg_type: type
    channel_id: int
    subscription: Subscription
    period_ns: int          # keep at most one message per period (0: every message)
    next_ns: int = 0
    taken: int = 0
    kept: int = 0
    losses: TopicLosses = field(default_factory=TopicLosses)


@dataclass
class _ParameterSnapshot:
    """The parameters of one node, fetched once (list, then get) into a metadata record."""
    node: str                   # fully qualified name
    names: Client               # rcl_interfaces/srv/ListParameters
    values: Client              # rcl_interfaces/srv/GetParameters
    requested: bool = False


def _parse_rate_limits(node: Node, entries: Sequence[str]) -> dict[str, float]:
    limits = {}
    for entry in entries:
        topic, sep, rate = entry.partition('=')
        try:
            hz = float(rate)
        except ValueError:
            hz = float('nan')
        if not sep or not topic.strip() or not hz > 0:
            raise ParameterError(f'{node.get_name()}: rate_limits entry {entry!r} is not '
                                 "'topic=rate' with a rate > 0 Hz (e.g. 'particles=10.0')")
        limits[topic.strip()] = hz
    return limits


class SessionRecorder(Node):
    """The recorder node; see the module docstring. ``exit_status``: 1 once a write failed."""

    exit_status: int                # 0, or 1 once a write failed
    session_id: str
    path: Path                      # the session file
    writer: SessionWriter

    def __init__(self, name: str = 'session_recorder', **node_options) -> None:
        """name : the node's name (its I/O node is ``<name>_io``); node_options : passed to
        rclpy's Node (e.g. context, parameter_overrides)."""
        super().__init__(name, **node_options)
        self.exit_status = 0
        self._values: dict[str, Any] = {}
        p = self._param
        topics = p('topics', list(WORKSTATION_TOPICS), 'topics to record (relative names resolve '
                   'in the node namespace); each is subscribed when a publisher appears')
        parameter_nodes = p('parameter_nodes', list(WORKSTATION_NODES), 'nodes whose parameters '
                            'are recorded (relative names resolve in the node namespace)')
        best_effort = p('best_effort_topics', ['servo_cf'], 'topics subscribed best effort '
                        'whatever their publishers offer (the device commands, offered reliable '
                        'for drivers: at 1 kHz an acknowledged subscription cost the recorder '
                        'about 2 % of a core)')
        rate_limits = p('rate_limits', ['particles=10.0'],
                        "'topic=Hz': keep at most this many messages a second (drop the rest)")
        output = p('output', '', 'session file to write (empty: '
                   '<output_dir>/session_<session_id>.mcap); an existing file is refused')
        output_dir = p('output_dir', '.', 'folder of session files when output is empty')
        session_id = p('session_id', '', 'session id (empty: UTC date and time + random suffix)')
        scene_path = p('scene_path', '', 'scene YAML of the session, attached to the file '
                       '(empty: none)')
        model_hash = p('model_hash', '', 'content hash of the simulated model')
        chunk_period = p('chunk_period', 1.0, 'a chunk is written (and fsynced) this long after '
                         'its first message: the most a crash can lose', low=0.01, high=60.0,
                         unit='s')
        chunk_max_bytes = p('chunk_max_bytes', 4 * 2 ** 20, 'a chunk is also written once this '
                            'large (uncompressed)', low=4096, high=2 ** 30, unit='bytes')
        compression = p('compression', 'zstd', f'chunk compression: {", ".join(COMPRESSIONS)}')
        compression_level = p('compression_level', 1, 'zstd level (1 fast ... 19 small)',
                              low=-7, high=22)
        fsync = p('fsync', True, 'fsync every chunk (survives power loss, not only a crash)')
        history_depth = p('history_depth', 3000, 'reader history of each subscription: holds '
                          'what a reliable publisher resends after a stall of the recorder and '
                          'what arrives while the recorder lags (of a transient-local topic: at '
                          f'least {RECORD_QOS.depth}, its backlog)', low=1, high=100000)
        poll_period = p('poll_period', 0.05, 'how often the subscriptions are drained',
                        low=0.001, high=1.0, unit='s')
        discovery_period = p('discovery_period', 0.05, 'how often missing topics are looked '
                             'for (a topic that appears later loses up to this much and the '
                             'time its subscription takes to match)', low=0.01, high=60.0,
                             unit='s')
        check_choice(ParameterError, f'{name}: parameter compression', compression,
                     COMPRESSIONS)
        self._topics = [self._resolve(t, 'topics') for t in topics]
        limits = {self._resolve(t, 'rate_limits'): hz
                  for t, hz in _parse_rate_limits(self, rate_limits).items()}
        unrecorded = sorted(set(limits) - set(self._topics))
        if unrecorded:
            self.get_logger().warning(f'rate_limits of topics that are not recorded are ignored: '
                                      f'{", ".join(unrecorded)}')
        self._best_effort = {self._resolve(t, 'best_effort_topics') for t in best_effort}
        self._period_ns = {t: int(NS_PER_S / hz) for t, hz in limits.items()
                           if t in self._topics}
        self._history_depth = history_depth
        self.session_id = session_id or (time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())
                                         + '-' + uuid.uuid4().hex[:6])
        scene = self._read_scene(scene_path)
        model = self._scene_model(scene, model_hash)
        path = Path(output) if output else Path(output_dir) / f'session_{self.session_id}.mcap'
        self.path = path
        self._taps: list[_Tap] = []
        self._losses_unrecorded = False     # losses found since the last record of them
        try:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                self.writer = SessionWriter(path, chunk_period_s=chunk_period,
                                            chunk_max_bytes=chunk_max_bytes,
                                            compression=compression,
                                            compression_level=compression_level, fsync=fsync)
            except OSError as exc:
                raise ParameterError(f'{name}: cannot create the session file {path}: '
                                     f'{exc.strerror or exc}') from None
            self._write_session_header(scene, model)
        except RecordingStopped as exc:  # the disk is full from the start: as when it fills later
            self._stop(exc)
            return
        self._failed_topics: set[str] = set()
        self._io = rclpy.create_node(f'{name}_io', namespace=self.get_namespace(),
                                     context=self.context, use_global_arguments=False,
                                     start_parameter_services=False)
        self._snapshots = [self._snapshot(n) for n in parameter_nodes]
        self._discover()
        self._poll_timer = self.create_timer(poll_period, self._poll)
        self._discovery_timer = self.create_timer(discovery_period, self._discover)
        self.get_logger().info(f'recording session {self.session_id} to {path} '
                               f'(topics: {", ".join(self._topics)})')

    # -- setup ----------------------------------------------------------------------------------

    def _param(self, name: str, default: Any, description: str, **kwargs: Any) -> Any:
        value = declare(self, name, default, description, **kwargs)
        self._values[name] = value
        return value

    def _resolve(self, name: str, parameter: str, kind: str = 'topic') -> str:
        """The full name of a topic or node name of a parameter (relative: in this namespace)."""
        try:
            return self.resolve_topic_name(name)   # node names resolve as topic names do
        except RuntimeError as exc:  # rclpy's RCLError
            reason = str(exc).removeprefix('failed to resolve name: ').split(', at ')[0]
            raise ParameterError(f'{self.get_name()}: parameter {parameter}: {name!r} is not a '
                                 f'valid {kind} name ({reason})') from None

    def _snapshot(self, node: str) -> _ParameterSnapshot:
        name = self._resolve(node, 'parameter_nodes', 'node')
        return _ParameterSnapshot(
            name, self.create_client(ListParameters, f'{name}/list_parameters'),
            self.create_client(GetParameters, f'{name}/get_parameters'))

    def _read_scene(self, scene_path: str) -> tuple[Path, bytes] | None:
        if not scene_path:
            return None
        path = Path(scene_path).expanduser().resolve()
        try:
            return path, path.read_bytes()
        except OSError as exc:
            raise ParameterError(f'{self.get_name()}: parameter scene_path: cannot read '
                                 f'{scene_path}: {exc.strerror or exc}') from None

    def _scene_model(self, scene: tuple[Path, bytes] | None, model_hash: str) -> TissueModel | None:
        """The model of the scene (from the model cache, where the simulator left it), checked
        against ``model_hash`` when that is given."""
        if scene is None:
            return None
        try:
            model = model_for_scene(scene[0])
        except InputError as exc:
            raise ParameterError(f'{self.get_name()}: parameter scene_path: {exc}') from None
        if model_hash and model.hash != model_hash:
            raise ParameterError(f'{self.get_name()}: parameter model_hash: the scene '
                                 f'{scene[0]} gives model {model.hash[:12]}, not '
                                 f'{model_hash[:12]}')
        return model

    def _write_session_header(self, scene: tuple[Path, bytes] | None,
                              model: TissueModel | None) -> None:
        now = time.time_ns()
        self._values['use_sim_time'] = self.get_parameter('use_sim_time').value
        info = {'session_id': self.session_id, 'software_version': __version__,
                'model_hash': model.hash if model else self._values['model_hash'],
                'model_attachment': MODEL_ATTACHMENT if model else '',
                'scene_path': str(scene[0]) if scene else '',
                'scene_attachment': scene[0].name if scene else '',
                'scene_sha256': hashlib.sha256(scene[1]).hexdigest() if scene else '',
                'started_at_ns': str(now), 'node': self.get_fully_qualified_name(),
                'ros_distro': os.environ.get('ROS_DISTRO', 'jazzy'),
                'session_format': SESSION_FORMAT, 'cpu': cpu_name(),
                'parameters': json.dumps(self._values, sort_keys=True)}
        self.writer.add_metadata(SESSION_METADATA, info)
        if scene:
            self.writer.add_attachment(scene[0].name, 'application/yaml', scene[1],
                                       log_time=now, create_time=scene[0].stat().st_mtime_ns)
        if model:
            self.writer.add_attachment(MODEL_ATTACHMENT, MODEL_MEDIA_TYPE, model.to_bytes(),
                                       log_time=now)

    # -- topics ---------------------------------------------------------------------------------

    def _discover(self) -> None:
        """Subscribe each configured topic that has publishers and is not recorded yet; ask each
        node of ``parameter_nodes`` that has appeared for its parameters."""
        if self.writer.closed:
            return
        for snapshot in self._snapshots:
            if not snapshot.requested and snapshot.names.service_is_ready():
                snapshot.requested = True
                snapshot.names.call_async(ListParameters.Request()).add_done_callback(
                    lambda future, snapshot=snapshot: self._on_parameter_names(snapshot, future))
        recorded = {tap.topic for tap in self._taps}
        for topic in self._topics:
            if topic in recorded or topic in self._failed_topics:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            types = sorted({info.topic_type for info in infos})
            if len(types) > 1:
                self._failed_topics.add(topic)
                self.get_logger().error(f'not recording {topic}: its publishers disagree on the '
                                        f'type ({", ".join(types)})')
                continue
            try:
                msg_type = message_class(types[0])
                type_hash = str(infos[0].topic_type_hash)
                channel_id = self.writer.add_topic(
                    topic, types[0],
                    qos_profiles_yaml([profile_dict(i.qos_profile) for i in infos]),
                    '' if type_hash == 'INVALID' else type_hash)
            except DefinitionError as exc:
                self._failed_topics.add(topic)
                self.get_logger().error(f'not recording {topic}: {exc}')
                continue
            except RecordingStopped as exc:
                self._stop(exc)
                return
            reliable = topic not in self._best_effort and all(
                i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in infos)
            # a latched publisher's backlog arrives at once on matching (module docstring)
            depth = (max(self._history_depth, RECORD_QOS.depth) if latched
                     else self._history_depth)
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=depth,
                reliability=ReliabilityPolicy.RELIABLE if reliable
                else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                else DurabilityPolicy.VOLATILE)
            # taken by _poll, never by an executor: the callback is not called
            subscription = self._io.create_subscription(msg_type, topic, lambda _msg: None, qos,
                                                        raw=True)
            self._taps.append(_Tap(topic, msg_type, channel_id, subscription,
                                   self._period_ns.get(topic, 0)))
            self.get_logger().info(f'recording {topic} ({types[0]}, {len(infos)} publisher(s), '
                                   f'{qos.reliability.name.lower()})')

    def _on_parameter_names(self, snapshot: _ParameterSnapshot, future) -> None:
        try:
            names = list(future.result().result.names)
        except Exception as exc:    # no answer (the node went away): ask again at discovery
            self._parameters_failed(snapshot, exc)
            return
        snapshot.values.call_async(GetParameters.Request(names=names)).add_done_callback(
            lambda values: self._on_parameter_values(snapshot, names, values))

    def _parameters_failed(self, snapshot: _ParameterSnapshot, exc: Exception) -> None:
        snapshot.requested = False
        self.get_logger().warning(f'parameters of {snapshot.node} not received ({exc!r}): '
                                  'asked again', throttle_duration_sec=5.0)

    def _on_parameter_values(self, snapshot: _ParameterSnapshot, names: list[str],
                             future) -> None:
        try:
            values = {name: json.dumps(parameter_value_to_python(value))
                      for name, value in zip(names, future.result().values)}
        except Exception as exc:    # as above
            self._parameters_failed(snapshot, exc)
            return
        if self.writer.closed:
            return
        try:
            self.writer.add_metadata(PARAMETERS_METADATA + snapshot.node, values)
        except RecordingStopped as exc:
            self._stop(exc)
            return
        self.get_logger().info(f'recorded the {len(values)} parameters of {snapshot.node}')

    # -- recording ------------------------------------------------------------------------------

    def _poll(self) -> None:
        """Take every waiting message, count the gaps in their sequence numbers, write them in
        receive-time order, close a due chunk (and then record the losses, if there are new)."""
        batch = []
        lost: dict[str, int] = {}
        for tap in self._taps:
            handle = tap.subscription.handle
            with handle:
                for _ in range(2 * tap.subscription.qos_profile.depth):
                    taken = handle.take_message(tap.msg_type, True)
                    if taken is None:
                        break
                    data, info = taken
                    received = info['received_timestamp'] or time.time_ns()
                    sequence = info.get('publication_sequence_number') or 0
                    tap.taken += 1
                    if sequence:
                        gap = tap.losses.add(sequence, handle.get_publisher_count)
                        if gap:
                            lost[tap.topic] = lost.get(tap.topic, 0) + gap
                    if tap.period_ns:
                        if received < tap.next_ns:
                            continue
                        # one period after the last slot (the rate holds on average despite
                        # jitter), or after this message if the topic was quiet for longer
                        late = received - tap.next_ns >= tap.period_ns
                        tap.next_ns = (received if late else tap.next_ns) + tap.period_ns
                    tap.kept += 1
                    batch.append((received, info['source_timestamp'], tap.channel_id, data,
                                  sequence))
        if lost:
            self._losses_unrecorded = True
            self.get_logger().warning(
                'lost ' + ', '.join(f'{n} messages of {topic}' for topic, n in lost.items())
                + ' (gaps in their publishers\' sequence numbers; so far '
                + ', '.join(f'{t.topic} {t.losses.lost}' for t in self._taps if t.losses.lost)
                + ')', throttle_duration_sec=WARN_PERIOD_S)
        batch.sort(key=lambda item: item[0])
        try:
            for received, sent, channel_id, data, sequence in batch:
                self.writer.add_message(channel_id, received, sent, data, sequence)
            if self.writer.flush_if_due() and self._losses_unrecorded:
                self._record_losses()
        except RecordingStopped as exc:
            self._stop(exc)

    def _record_losses(self) -> None:
        """The losses so far into the file (a metadata record: the last one holds)."""
        self.writer.add_metadata(LOSSES_METADATA,
                                 losses_record({t.topic: t.losses for t in self._taps}))
        self._losses_unrecorded = False

    def _stop(self, exc: RecordingStopped) -> None:
        """A write failed: the writer has closed the file; stop and end the node (status 1)."""
        self.get_logger().error(str(exc))
        self.exit_status = 1
        for timer in (getattr(self, '_poll_timer', None), getattr(self, '_discovery_timer', None)):
            if timer is not None:
                timer.cancel()
        self.context.try_shutdown()

    def destroy_node(self) -> None:
        """Close the session file (whatever ended the node), then the nodes."""
        writer = getattr(self, 'writer', None)
        if writer is not None and not writer.closed:
            try:
                if self.context.ok():
                    self._poll()  # what arrived since the last poll
                if not writer.closed:
                    self._record_losses()
                writer.close()
            except RecordingStopped as exc:
                self.get_logger().error(str(exc))
                self.exit_status = 1
        if writer is not None and self.exit_status == 0:
            counts = ', '.join(f'{t.topic} {t.kept}' + (f' of {t.taken}' if t.period_ns else '')
                               for t in self._taps) or 'no topics'
            self.get_logger().info(f'closed {self.path}: {writer.message_count} messages '
                                   f'({counts})')
            lost = [t for t in self._taps if t.losses.lost]
            if lost:
                self.get_logger().warning(
                    "lost by the recorder (gaps in the publishers' sequence numbers): "
                    + ', '.join(f'{t.topic} {t.losses.lost} in {t.losses.gaps} gap'
                                + 's' * (t.losses.gaps != 1)
                                for t in lost))
        io = getattr(self, '_io', None)
        if io is not None:
            io.destroy_node()
        super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``session_recorder`` (``ros2 run haptic_anatomy session_recorder``)."""
    # a file-size limit must end the recording with an error, not kill the process
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    return run_node(SessionRecorder, argv, description='Record the workstation topics to an MCAP '
                    'session file (rosbag2 layout).', params_file='recorder.yaml')


if __name__ == '__main__':
    raise SystemExit(main())
