"""Writing session recordings: MCAP files in the layout of rosbag2_storage_mcap (ROS 2 Jazzy).

What makes a file a rosbag2 MCAP file (``ros2 bag info/play``, Foxglove, ``rosbags`` read it):

- header profile ``ros2``; one schema per message type, named ``pkg/msg/Type``, encoding
  ``ros2msg``, holding the ``.msg`` text followed by every dependency (a line of 80 ``=``,
  ``MSG: pkg/Type``, its text; recursively, each once; :func:`message_definition` follows
  rosbag2's ``message_definition_cache.cpp`` exactly);
- one channel per topic, message encoding ``cdr``, metadata ``offered_qos_profiles`` (the YAML
  rosbag2 writes, :func:`qos_profiles_yaml`) and ``topic_type_hash`` (``RIHS01_...``);
- messages as serialised by the publisher, log time = receive time, publish time = source time;
- zstd- (or lz4-) compressed chunks, each followed by its message indexes; a summary with schemas,
  channels, statistics, chunk, attachment and metadata indexes and summary offsets; a ``rosbag2``
  metadata record (``serialized_metadata``, bag metadata version 9) when the file is opened and
  again when it is closed.

Deliberate differences, all within the MCAP specification and read by every reader above: schema
and channel records are written in the data section the moment a topic is added (rosbag2 puts them
in the current chunk), so that they survive a crash and a corrupt chunk costs only its own messages;
chunks carry the CRC of their content (rosbag2 writes 0) so that corruption is detected; chunks are
closed by age (``chunk_period_s``) as well as by size, and each is written and fsync'ed at once.

Crash safety (:class:`SessionWriter`): everything up to the last written chunk survives SIGKILL or
power loss (``haptic-anatomy recover`` then rewrites the file with its summary). A failed write
(full disk, file-size limit, I/O error) stops the recording: the partial chunk is cut off, the
summary is written where space allows (dropping the newest chunks until it fits) and
:class:`RecordingStopped` says what was kept.

Message records are packed here with :mod:`struct` (about 1 us each, against 13 us through
``mcap.writer.Writer``); every other record is built by the ``mcap`` library's record classes.
"""
from __future__ import annotations

import errno
import functools
import hashlib
import importlib
import json
import os
import platform
import re
import struct
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from importlib.metadata import version as _package_version
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import lz4.frame
import yaml
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer,
                          Header, McapRecord, MessageIndex, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)

from soft_tissue_sim import __version__
from soft_tissue_sim.errors import InputError, yaml_problem
from soft_tissue_sim.resources import share_directories

MAGIC = b'\x89MCAP0\r\n'
PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
#: Name of the metadata record rosbag2 reads back (key ``serialized_metadata``).
ROSBAG2_METADATA = 'rosbag2'
#: rosbag2 bag metadata version of Jazzy (QoS policies as strings, ``ros_distro``).
ROSBAG2_VERSION = 9
#: Name of this workstation's metadata record: session id, scene, model hash, parameters, version.
SESSION_METADATA = 'haptic_anatomy_session'
#: Its ``session_format``: what the file holds (topics, metadata), for the tools that read it.
SESSION_FORMAT = '1'
#: Metadata record of a node's parameters: this prefix + the node's name (name -> JSON value).
PARAMETERS_METADATA = 'parameters:'
#: s: a physics step lasts until the next one is received, at most this long; a longer wall-clock
#: gap (a pause or a stall) counts no more contact time, in the simulator's statistics as in grades.
MAX_CONTACT_GAP_S = 0.1
#: Attachment of the simulated model (its .npz file), and its media type.
MODEL_ATTACHMENT, MODEL_MEDIA_TYPE = 'model.npz', 'application/x-npz'
#: Writer identification in the MCAP header, in the form of rosbag2's ``libmcap 1.4.0``.
LIBRARY = f'haptic_anatomy {__version__}, mcap-python {_package_version("mcap")}'
COMPRESSIONS = ('zstd', 'lz4', 'none')
#: What the workstation records by default (relative names resolve in the recorder's namespace):
#: device pose and wrench (CRTK names), tool pose, feedback (per pose and per physics step),
#: simulator events, buttons, diagnostics, particles, the rest state.
WORKSTATION_TOPICS = ('measured_cp', 'servo_cf', 'tool_pose', 'feedback_wrench', 'physics_step',
                      'simulator_events', 'joy', '/diagnostics', 'particles', 'rest_particles',
                      'rest_surfaces')
#: Nodes whose parameters a session records (re-simulation needs them).
WORKSTATION_NODES = ('simulator', 'haptic_bridge')
#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it (sec, nsec).
INFINITE_DURATION = (9223372036, 854775807)

_MESSAGE_HEADER = struct.Struct('<BQHIQQ')  # opcode, record length, channel, sequence, times
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_UNKNOWN_TIME = 2 ** 63 - 1  # rosbag2's starting time of a bag without messages


class DefinitionError(InputError):
    """A message type whose .msg definition cannot be found or understood."""


# --- message definitions (rosbag2_storage_mcap/src/message_definition_cache.cpp) ----------------

_PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8',
                              'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})
_MAX_DEPTH = 50
DEFINITION_SEPARATOR = '=' * 80


def cpu_name() -> str:
    """The processor: model name, architecture and a hash of its feature flags (``/proc/cpuinfo``;
    the architecture alone where that is absent). Floating-point results are reproducible bit for
    bit on one such processor (the vector instructions used depend on the flags)."""
    fields: dict[str, str] = {}
    try:
        with open('/proc/cpuinfo') as info:
            for line in info:
                key, _, value = line.partition(':')
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if 'model name' not in fields:
        return platform.machine()
    flags = hashlib.sha256(fields.get('flags', '').encode()).hexdigest()[:8]
    return f'{fields["model name"]} ({platform.machine()}, flags {flags})'


def _split_type_name(type_name: str) -> tuple[str, str, str]:
    match = _PACKAGE_TYPENAME.match(type_name)
    if match is None:
        raise DefinitionError(f'message type {type_name!r} is not of the form pkg/msg/Type')
    package, namespace, name = match.groups()
    return package, (namespace or 'msg/').rstrip('/'), name


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    package, namespace, name = _split_type_name(type_name)
    for share in share_directories():
        path = share / package / namespace / f'{name}.msg'
        if path.is_file():
            return path.read_bytes().decode('utf-8')
    raise DefinitionError(f'no definition of {type_name}: {package}/{namespace}/{name}.msg is in '
                          f'none of {[str(d) for d in share_directories()]}')


def _dependencies(text: str, package: str) -> list[str]:
    found = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVE_TYPES:
            continue
        found.add(name if '/' in name else f'{package}/{name}')
    return sorted(found)  # rosbag2 keeps them in a std::set: byte-wise order


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The schema text rosbag2 stores for ``type_name`` ('geometry_msgs/msg/PoseStamped').

    The type's ``.msg`` text, then each dependency not yet written (depth first, dependencies of a
    type in byte-wise order) as a line of 80 ``=``, ``MSG: pkg/Type`` and its text. Read from the
    installed interface packages (:func:`share_directories`); raises DefinitionError if a type's
    ``.msg`` file is missing.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise DefinitionError(f'definition of {type_name} nests deeper than {_MAX_DEPTH}')
        text = _msg_text(name)
        out = [text]
        for dependency in _dependencies(text, _split_type_name(name)[0]):
            if dependency not in seen:
                seen.add(dependency)
                out.append(f'\n{DEFINITION_SEPARATOR}\nMSG: {dependency}\n')
                out.append(append(dependency, depth - 1))
        return ''.join(out)

    return append(type_name, _MAX_DEPTH)


#: A line of a .msg text that is not a comment: a field (type, array bound, name, default) or a
#: constant (type, NAME=value).
_MSG_LINE = re.compile(r'[a-zA-Z][a-zA-Z0-9_]*(?:/[a-zA-Z][a-zA-Z0-9_]*){0,2}(?:<=[0-9]+)?'
                       r'(?:\[(?:<=)?[0-9]*\])?\s+[a-zA-Z][a-zA-Z0-9_]*(?:\s*=.*|\s+.*)?')


def check_definition(type_name: str, text: str) -> None:
    """Raise DefinitionError if ``text`` is not a schema of ``type_name`` as
    :func:`message_definition` lays them out: a line that is neither a field, a constant nor a
    comment, a section that does not start with ``MSG: pkg/Type``, or a type used without a
    section (what one damaged byte of a recorded schema leaves)."""
    sections = text.split(f'\n{DEFINITION_SEPARATOR}\n')
    bodies = {type_name: sections[0]}
    for section in sections[1:]:
        head, _, body = section.partition('\n')
        if not head.startswith('MSG: '):
            raise DefinitionError(f'definition of {type_name}: a section starts with '
                                  f"{head[:40]!r}, not 'MSG: pkg/Type'")
        bodies[head.removeprefix('MSG: ')] = body
    for name, body in bodies.items():
        for number, line in enumerate(body.splitlines(), 1):
            line = line.strip()
            if line and not line.startswith('#') and not _MSG_LINE.fullmatch(line):
                raise DefinitionError(f'definition of {type_name}: line {number} of {name} is '
                                      f'neither a field nor a constant: {line[:60]!r}')
        missing = [d for d in _dependencies(body, _split_type_name(name)[0]) if d not in bodies]
        if missing:
            raise DefinitionError(f'definition of {type_name}: {name} uses {", ".join(missing)}, '
                                  'which it does not define')


@functools.lru_cache(maxsize=None)
def _installed_type_hashes() -> dict[str, str]:
    """RIHS01 hash -> 'pkg/msg/Type' of each installed message type (from its ``.json`` type
    description, whose first hash is its own)."""
    found: dict[str, str] = {}
    for share in share_directories():
        for path in sorted(share.glob('*/msg/*.json')):
            try:
                entry = json.loads(path.read_text())['type_hashes'][0]
                found.setdefault(entry['hash_string'], entry['type_name'])
            except (OSError, ValueError, KeyError, IndexError, TypeError):
                continue  # not a type description
    return found


def installed_type(type_hash: str) -> str | None:
    """The installed message type ('pkg/msg/Type') of a ``topic_type_hash`` (RIHS01_...);
    None if there is none."""
    return _installed_type_hashes().get(type_hash)


def message_class(type_name: str) -> type:
    """The generated Python class of 'pkg/msg/Type'; raises DefinitionError if not installed."""
    package, namespace, name = _split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError):
        raise DefinitionError(f'message type {type_name} is not installed '
                              f'(no Python module {package}.{namespace}.{name})') from None


# --- QoS -----------------------------------------------------------------------------------------

def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """``offered_qos_profiles`` text, byte for byte as rosbag2 (yaml-cpp, version 9) writes it.

    profiles : dicts with history, reliability, durability, liveliness (policy names as rmw spells
        them: 'keep_last', 'best_effort', 'transient_local', 'automatic', ...), depth (int),
        deadline, lifespan, liveliness_lease_duration ((sec, nsec) ints) and
        avoid_ros_namespace_conventions (bool)
    """
    if not profiles:
        return '[]'
    items = []
    for p in profiles:
        lines = [f"- history: {p['history']}", f"  depth: {int(p['depth'])}",
                 f"  reliability: {p['reliability']}", f"  durability: {p['durability']}"]
        for key in ('deadline', 'lifespan'):
            sec, nsec = p[key]
            lines += [f'  {key}:', f'    sec: {int(sec)}', f'    nsec: {int(nsec)}']
        sec, nsec = p['liveliness_lease_duration']
        lines += [f"  liveliness: {p['liveliness']}", '  liveliness_lease_duration:',
                  f'    sec: {int(sec)}', f'    nsec: {int(nsec)}',
                  '  avoid_ros_namespace_conventions: '
                  + ('true' if p['avoid_ros_namespace_conventions'] else 'false')]
        items.append('\n'.join(lines))
    return '\n'.join(items)


#: What every profile of an ``offered_qos_profiles`` text holds (as :func:`qos_profiles_yaml`
#: writes it; the durations as mappings of sec and nsec).
_QOS_KEYS = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
             'liveliness_lease_duration', 'avoid_ros_namespace_conventions')
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def parse_qos_profiles(text: str) -> list[dict]:
    """The profiles of an ``offered_qos_profiles`` text ('' holds none); ValueError if it is not a
    YAML list of QoS profiles (mappings of :data:`_QOS_KEYS`, durations of sec and nsec)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError as exc:
        raise ValueError(f'offered_qos_profiles is not YAML ({yaml_problem(exc)})') from None
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise ValueError('offered_qos_profiles is not a list of QoS profiles')
    for k, profile in enumerate(profiles):
        missing = [key for key in _QOS_KEYS if key not in profile]
        missing += [f'{key}.{part}' for key in _QOS_DURATIONS if key in profile
                    for part in ('sec', 'nsec')
                    if not isinstance(profile[key], dict) or part not in profile[key]]
        if missing:
            raise ValueError(f'offered_qos_profiles: profile {k + 1} has no {", ".join(missing)}')
    return profiles


# --- the writer ----------------------------------------------------------------------------------

class RecordingStopped(Exception):
    """Writing failed (disk full, file-size limit, I/O error); the file was closed as far as it
    could be. ``path``, ``messages_kept`` (readable in the file), ``messages_lost``, ``cause``."""

    def __init__(self, path: Path, cause: OSError, messages_kept: int, messages_lost: int,
                 closed: bool):
        reason = {errno.ENOSPC: 'the disk is full', errno.EFBIG: 'the file-size limit is reached',
                  errno.EDQUOT: 'the disk quota is exceeded'}.get(cause.errno, str(cause))
        ending = (f'the file is closed and valid with {messages_kept} messages; '
                  f'{messages_lost} messages after its last complete chunk are lost'
                  if closed else
                  f'the summary could not be written either: run `haptic-anatomy recover {path}` '
                  'where there is space')
        super().__init__(f'recording to {path} stopped: {reason} ({cause.strerror or cause}); '
                         + ending)
        self.path, self.cause, self.closed = path, cause, closed
        self.messages_kept, self.messages_lost = messages_kept, messages_lost


def record_bytes(record: McapRecord) -> bytes:
    """The bytes of an MCAP record: opcode, length, body."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


@dataclass
class _WrittenChunk:
    index: ChunkIndex
    counts: dict[int, int]


@dataclass
class _Topic:
    topic: str
    type_name: str
    qos: list[dict]     # offered_qos_profiles, parsed
    type_hash: str


@dataclass
class _Stats:
    messages: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    start: int = _UNKNOWN_TIME
    end: int = 0


class SessionWriter:
    """One MCAP session file being written (see the module docstring for the layout).

    path : new file (an existing one is refused); its name goes into the rosbag2 metadata
    chunk_period_s : s, a chunk is closed this long after its first message (:meth:`flush_if_due`);
        bounds what a crash can lose
    chunk_max_bytes : a chunk is also closed once its content is this large
    compression : 'zstd', 'lz4' or 'none'; compression_level : zstd level (1 fast ... 19 small)
    fsync : fsync after every chunk (and the folder once, for the new file's entry), so that it
        survives a power loss as well as a crash
    clock : monotonic seconds, for chunk ages

    Raises OSError (from opening the file). add_* methods and :meth:`flush_chunk` raise
    :class:`RecordingStopped` once a write fails; the file is then already closed.
    """

    def __init__(self, path: str | os.PathLike, *, chunk_period_s: float = 1.0,
                 chunk_max_bytes: int = 4 * 2 ** 20, compression: str = 'zstd',
                 compression_level: int = 1, fsync: bool = True, library: str = LIBRARY,
                 clock: Callable[[], float] = time.monotonic):
        if compression not in COMPRESSIONS:
            raise ValueError(f'compression must be one of {COMPRESSIONS}, not {compression!r}')
        self.path = Path(path)
        self.chunk_period_s = float(chunk_period_s)
        self.chunk_max_bytes = int(chunk_max_bytes)
        self._compression = '' if compression == 'none' else compression
        self._zstd = zstandard.ZstdCompressor(level=compression_level)
        self._fsync = fsync
        self._clock = clock
        self._schemas: dict[int, Schema] = {}
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[int, Channel] = {}
        self._topics: dict[int, _Topic] = {}
        self._chunks: list[_WrittenChunk] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._stats = _Stats()
        self._buffer = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = defaultdict(list)
        self._opened_at: float | None = None
        self._failure: RecordingStopped | None = None
        self.closed = False
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._end = 0
        self._append(MAGIC + record_bytes(Header(profile=PROFILE, library=library)))
        self._add_metadata_record(ROSBAG2_METADATA,
                                  {'serialized_metadata': self._rosbag2_metadata()})
        self._sync()
        if fsync:
            self._sync_folder()

    # -- what goes in ----------------------------------------------------------------------------

    @property
    def message_count(self) -> int:
        """Messages added so far (written or in the open chunk)."""
        return sum(self._stats.messages.values()) + self._pending_count()

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Schema record (written at once); returns its id. One schema per name."""
        if name in self._schema_ids:
            return self._schema_ids[name]
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._append(record_bytes(schema))
        self._schemas[schema.id] = schema
        self._schema_ids[name] = schema.id
        return schema.id

    def add_channel(self, topic: str, schema_id: int, metadata: Mapping[str, str],
                    message_encoding: str = MESSAGE_ENCODING) -> int:
        """Channel record (written at once); returns its id. ValueError (nothing written) if its
        ``offered_qos_profiles`` is not a YAML list of QoS profiles (:func:`parse_qos_profiles`)."""
        try:
            qos = parse_qos_profiles(metadata.get('offered_qos_profiles', ''))
        except ValueError as exc:
            raise ValueError(f'topic {topic}: {exc}') from None
        channel = Channel(id=len(self._channels) + 1, topic=topic, schema_id=schema_id,
                          message_encoding=message_encoding, metadata=dict(metadata))
        self._append(record_bytes(channel))
        self._channels[channel.id] = channel
        schema = self._schemas.get(schema_id)
        self._topics[channel.id] = _Topic(topic, schema.name if schema else '', qos,
                                          channel.metadata.get('topic_type_hash', ''))
        return channel.id

    def add_topic(self, topic: str, type_name: str, offered_qos_profiles: str,
                  type_hash: str = '') -> int:
        """Schema (the full definition, :func:`message_definition`) and channel of a ROS topic,
        as rosbag2's ``create_topic``; returns the channel id. ``type_hash``: '' if unknown."""
        schema_id = self.add_schema(type_name, SCHEMA_ENCODING,
                                    message_definition(type_name).encode())
        return self.add_channel(topic, schema_id, {'offered_qos_profiles': offered_qos_profiles,
                                                   'topic_type_hash': type_hash})

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes,
                    sequence: int = 0) -> None:
        """A serialised message into the open chunk.

        log_time : int ns, receive time; publish_time : int ns, source time; sequence : uint32
        """
        if self._failure is not None:
            raise self._failure
        buffer = self._buffer
        if not buffer:
            self._opened_at = self._clock()
        self._index[channel_id].append((log_time, len(buffer)))
        buffer += _MESSAGE_HEADER.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id,
                                       sequence & 0xFFFFFFFF, log_time, publish_time)
        buffer += data
        if len(buffer) >= self.chunk_max_bytes:
            self.flush_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Metadata record (key -> value strings), written at once."""
        self._add_metadata_record(name, dict(data))
        self._sync()

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time: int,
                       create_time: int = 0) -> None:
        """Attachment record (a file kept with the session), written at once. Times: int ns."""
        offset = self._end
        record = record_bytes(Attachment(create_time=create_time, log_time=log_time, name=name,
                                         media_type=media_type, data=data))
        self._append(record)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=len(record), log_time=log_time, create_time=create_time,
            data_size=len(data), name=name, media_type=media_type))
        self._sync()

    # -- chunks and closing ------------------------------------------------------------------------

    def flush_if_due(self) -> bool:
        """Close the open chunk if its first message is ``chunk_period_s`` old; True if closed."""
        if self._buffer and self._clock() - self._opened_at >= self.chunk_period_s:
            self.flush_chunk()
            return True
        return False

    def flush_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes; fsync (if enabled)."""
        if self._failure is not None:
            raise self._failure
        if not self._buffer:
            return
        content = bytes(self._buffer)
        if self._compression == 'zstd':
            data = self._zstd.compress(content)
        elif self._compression == 'lz4':
            data = lz4.frame.compress(content)
        else:
            data = content
        times = [t for entries in self._index.values() for t, _ in entries]
        chunk = record_bytes(Chunk(message_start_time=min(times), message_end_time=max(times),
                                   uncompressed_size=len(content),
                                   uncompressed_crc=zlib.crc32(content),
                                   compression=self._compression, data=data))
        start = self._end
        indexes = RecordBuilder()
        offsets = {}
        for channel_id in sorted(self._index):
            offsets[channel_id] = start + len(chunk) + indexes.count
            MessageIndex(channel_id=channel_id, records=self._index[channel_id]).write(indexes)
        index_bytes = indexes.end()
        written = _WrittenChunk(
            ChunkIndex(message_start_time=min(times), message_end_time=max(times),
                       chunk_start_offset=start, chunk_length=len(chunk),
                       message_index_offsets=offsets, message_index_length=len(index_bytes),
                       compression=self._compression, compressed_size=len(data),
                       uncompressed_size=len(content)),
            {channel_id: len(entries) for channel_id, entries in self._index.items()})
        self._append(chunk + index_bytes)
        self._chunks.append(written)
        self._count_chunk(written, +1)
        self._buffer = bytearray()
        self._index = defaultdict(list)
        self._sync()

    def close(self) -> None:
        """Write the open chunk, the final rosbag2 metadata and the summary; close the file.

        Safe to call again, and after an interruption in the middle of a write (the partial
        write is cut off and redone). Raises RecordingStopped if the disk fills up meanwhile.
        """
        if self.closed:
            return
        if self._failure is not None:
            raise self._failure
        os.ftruncate(self._fd, self._end)
        self.flush_chunk()
        self._add_metadata_record(ROSBAG2_METADATA,
                                  {'serialized_metadata': self._rosbag2_metadata()})
        self._append(self._summary())
        self._sync()
        self._close_fd()

    def discard(self) -> None:
        """Close without a summary and delete the file (an aborted rewrite)."""
        if not self.closed:
            self._close_fd()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        if not self.closed and self._failure is None:
            self.close()

    # -- internals ---------------------------------------------------------------------------------

    def _pending_count(self) -> int:
        return sum(len(entries) for entries in self._index.values())

    def _count_chunk(self, chunk: _WrittenChunk, sign: int) -> None:
        for channel_id, count in chunk.counts.items():
            self._stats.messages[channel_id] += sign * count
        starts = [c.index.message_start_time for c in self._chunks]
        ends = [c.index.message_end_time for c in self._chunks]
        self._stats.start = min(starts) if starts else _UNKNOWN_TIME
        self._stats.end = max(ends) if ends else 0

    def _add_metadata_record(self, name: str, data: dict[str, str]) -> None:
        offset = self._end
        record = record_bytes(Metadata(name=name, metadata=data))
        self._append(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def _append(self, data: bytes) -> None:
        """Write ``data`` at the end of the valid part; a failure stops the recording."""
        if self._failure is not None:
            raise self._failure
        try:
            self._write_at_end(data)
        except OSError as exc:
            self._stop(exc)

    def _write_at_end(self, data: bytes) -> None:
        view = memoryview(data)
        position = self._end
        while view:
            written = os.pwrite(self._fd, view, position)
            position += written
            view = view[written:]
        self._end = position

    def _sync(self) -> None:
        if self._fsync and self._failure is None:
            try:
                os.fsync(self._fd)
            except OSError as exc:
                self._stop(exc)

    def _sync_folder(self) -> None:
        """fsync the folder of the new file: without it a power loss may leave no file at all."""
        try:
            fd = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
        except OSError:
            return  # a folder one may write in but not read (mode -wx): it cannot be synced
        try:
            os.fsync(fd)
        except OSError as exc:
            if exc.errno != errno.EINVAL:  # EINVAL: a file system that does not sync folders
                self._stop(exc)
        finally:
            os.close(fd)

    def _stop(self, cause: OSError) -> None:
        """After a failed write: close with a summary, dropping the newest chunks until it fits."""
        lost = self._pending_count()
        self._buffer = bytearray()
        self._index = defaultdict(list)
        closed = False
        while not closed:
            os.ftruncate(self._fd, self._end)
            self._metadata_indexes = [m for m in self._metadata_indexes if m.offset < self._end]
            self._attachment_indexes = [a for a in self._attachment_indexes
                                        if a.offset < self._end]
            try:
                self._write_at_end(self._summary())
                os.fsync(self._fd)
                closed = True
            except OSError:
                if not self._chunks:
                    break
                dropped = self._chunks.pop()
                self._count_chunk(dropped, -1)
                lost += sum(dropped.counts.values())
                self._end = dropped.index.chunk_start_offset
        kept = sum(self._stats.messages.values())
        self._failure = RecordingStopped(self.path, cause, kept, lost, closed)
        self._close_fd()
        raise self._failure

    def _close_fd(self) -> None:
        self.closed = True
        os.close(self._fd)

    def _rosbag2_metadata(self) -> str:
        """The bag metadata (version 9) rosbag2 keeps in its ``rosbag2`` metadata record."""
        count = sum(self._stats.messages.values())
        start = self._stats.start
        duration = self._stats.end - start if count else 0
        name = self.path.name
        topics = [{'topic_metadata': {'name': t.topic, 'type': t.type_name,
                                      'serialization_format': self._channels[cid].message_encoding,
                                      'offered_qos_profiles': t.qos,
                                      'type_description_hash': t.type_hash},
                   'message_count': self._stats.messages.get(cid, 0)}
                  for cid, t in self._topics.items()]
        info = {'version': ROSBAG2_VERSION, 'storage_identifier': 'mcap',
                'duration': {'nanoseconds': duration},
                'starting_time': {'nanoseconds_since_epoch': start},
                'message_count': count, 'topics_with_message_count': topics,
                'compression_format': '', 'compression_mode': '',
                'relative_file_paths': [name],
                'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                           'duration': {'nanoseconds': duration}, 'message_count': count}],
                'custom_data': None, 'ros_distro': os.environ.get('ROS_DISTRO', 'jazzy')}
        return yaml.safe_dump(info, sort_keys=False, default_flow_style=False).rstrip('\n')

    def _summary(self) -> bytes:
        """DataEnd, summary section, summary offsets, footer and closing magic."""
        data_end = record_bytes(DataEnd(data_section_crc=0))
        summary_start = self._end + len(data_end)
        stats = self._stats
        count = sum(stats.messages.values())
        groups = [
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [Statistics(
                message_count=count, schema_count=len(self._schemas),
                channel_count=len(self._channels),
                attachment_count=len(self._attachment_indexes),
                metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunks),
                message_start_time=stats.start if count else 0,
                message_end_time=stats.end if count else 0,
                channel_message_counts={cid: stats.messages.get(cid, 0)
                                        for cid in self._channels})]),
            (Opcode.CHUNK_INDEX, [c.index for c in self._chunks]),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        summary = RecordBuilder()
        offsets = []
        for opcode, records in groups:
            if not records:
                continue
            group_start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode,
                                         group_start=summary_start + group_start,
                                         group_length=summary.count - group_start))
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        body = summary.end()
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, summary_start,
                                     summary_offset_start), zlib.crc32(body))
        footer = record_bytes(Footer(summary_start=summary_start,
                                     summary_offset_start=summary_offset_start, summary_crc=crc))
        return data_end + body + footer + MAGIC
