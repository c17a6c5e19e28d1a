"""Writing session files: :class:`SessionWriter`, MCAP in rosbag2's layout (docs/sessions.md).

Schema and channel records go into the data section the moment a topic is added; messages into
zstd- (or lz4-) compressed chunks, each closed by age (``chunk_period_s``) or size, written with
its message indexes, its content's CRC, and fsync'ed at once; the summary and the final
``rosbag2`` metadata record when the file is closed. Everything up to the last written chunk
survives a crash or a power loss (``haptic-anatomy recover`` then rewrites the file). A failed
write (full disk, file-size limit, I/O error) stops the recording with as much of the file closed
as fits, and :class:`RecordingStopped` says what was kept. Times are int ns.

Message records are packed with :mod:`struct`; every other record is built by the ``mcap``
library's record classes.
"""
from __future__ import annotations

import errno
import os
import struct
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from importlib.metadata import version as _package_version
from pathlib import Path
from typing import Any, Callable, Mapping

import lz4.frame
import yaml
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer,
                          Header, MessageIndex, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

from soft_tissue_sim import __version__

from .definitions import message_definition
from .layout import (MAGIC, MESSAGE_ENCODING, PROFILE, ROSBAG2_METADATA, ROSBAG2_VERSION,
                     SCHEMA_ENCODING, record_bytes)
from .qos_yaml import parse_qos_profiles

#: Writer identification in the MCAP header, in the form of rosbag2's ``libmcap 1.4.0``.
LIBRARY = f'haptic_anatomy {__version__}, mcap-python {_package_version("mcap")}'
COMPRESSIONS = ('zstd', 'lz4', 'none')

_MESSAGE_HEADER = struct.Struct('<BQHIQQ')  # opcode, record length, channel, sequence, times
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_UNKNOWN_TIME = 2 ** 63 - 1  # rosbag2's starting time of a bag without messages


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
    """One MCAP session file being written (its layout: docs/sessions.md).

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
