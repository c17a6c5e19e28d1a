"""Reading complete session files (MCAP, rosbag2 layout) through their summary.

:func:`read_summary` opens a complete file through its summary and refuses anything else with a
:class:`RecordingFileError` that names the file and says what is wrong (not MCAP, not a ROS 2
recording, truncated, corrupt summary). :func:`iter_messages` then gives its messages in log-time
order, chunk by chunk, skipping (and reporting) a chunk that does not decode; :func:`read_channels`
gives whole channels as arrays. Times are int ns. Files that may be truncated or damaged are
walked record by record by :func:`.scan.scan`.

Chunk contents are parsed with :mod:`struct` (grading reads millions of messages); the other
records are decoded by the ``mcap`` library's record classes.
"""
from __future__ import annotations

import heapq
import io
import itertools
import json
import mmap
import os
import struct
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer,
                          Header, McapRecord, MessageIndex, Metadata, MetadataIndex, Schema,
                          Statistics)

from soft_tissue_sim.errors import InputError

from .layout import (LOSSES_METADATA, MAGIC, PARAMETERS_METADATA, PROFILE, SESSION_FORMAT,
                     SESSION_METADATA, WORKSTATION_TOPICS, record_bytes)
from .losses import RecordedLoss, parse_record
from .qos_yaml import parse_qos_profiles

_RECORD_HEADER = struct.Struct('<BQ')
_MESSAGE_FIELDS = struct.Struct('<HIQQ')
_FOOTER_SIZE = 1 + 8 + 20
_DECODERS = {
    Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read, Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.DATA_END: DataEnd.read,
}


class RecordingFileError(InputError):
    """A recording that cannot be used as it is; the message names the file and the problem."""


class Problems(list):
    """The distinct problems reported, in order; an ``on_problem`` callback for
    :func:`iter_messages` and :func:`read_channels` (a chunk that does not decode is reported
    once, however many channels it holds)."""

    def __call__(self, problem: str) -> None:
        if problem not in self:
            self.append(problem)


class Message(NamedTuple):
    """One recorded message: channel id, log (receive) and publish (source) times in int ns,
    the publisher's sequence number and the CDR bytes."""
    channel_id: int
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


class _Damaged(Exception):
    """Bytes that do not decode as the record they should be."""


@contextmanager
def _mapped(path: Path) -> Iterator[mmap.mmap | bytes]:
    try:
        with open(path, 'rb') as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                yield b''
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                yield buf
    except FileNotFoundError:
        raise RecordingFileError(f'{path}: no such file') from None
    except IsADirectoryError:
        raise RecordingFileError(f'{path}: is a directory, not an MCAP file') from None
    except PermissionError:
        raise RecordingFileError(f'{path}: permission denied') from None


def _frame(buf, position: int, end: int) -> tuple[int, int, int]:
    """(opcode, body start, body end) of the record at ``position``; _Damaged if it overruns."""
    if position + 9 > end:
        raise _Damaged(f'record header at byte {position} is cut off')
    opcode, length = _RECORD_HEADER.unpack_from(buf, position)
    if position + 9 + length > end:
        raise _Damaged(f'record at byte {position} ({length} bytes) runs past the end')
    return opcode, position + 9, position + 9 + length


def _decode(opcode: int, body: bytes) -> McapRecord:
    try:
        return _DECODERS[opcode](ReadDataStream(io.BytesIO(body)))
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
        reason = str(exc) or 'a field runs past its end'  # mcap's EndOfFile has no text
        raise _Damaged(f'{_name(opcode)} record does not decode ({reason})') from None


def _name(opcode: int) -> str:
    """'message index' for Opcode.MESSAGE_INDEX."""
    return Opcode(opcode).name.lower().replace('_', ' ')


def _decode_exact(opcode: int, body: bytes) -> McapRecord:
    """The record of a body that has no CRC of its own to check it (a data-section record); also
    _Damaged if it does not encode back to the same bytes (a length field inside it that runs past
    it, bytes left over) or, for an attachment, if its CRC (when set) does not match."""
    record = _decode(opcode, body)
    again = record_bytes(record)[9:]
    if opcode == Opcode.ATTACHMENT:
        crc, = struct.unpack_from('<I', body, len(body) - 4)
        if crc and crc != zlib.crc32(body[:-4]):
            raise _Damaged('attachment CRC mismatch')
        if crc:             # it covers every byte: nothing left for the re-encoding to find
            return record
        again, body = again[:-4], body[:-4]  # mcap writes the CRC; a writer may leave it 0
    if again != body:
        raise _Damaged(f'{_name(opcode)} record does not match its own fields (a length in it is '
                       'damaged)')
    return record


def _record_at(buf, offset: int, length: int, opcode: int) -> McapRecord:
    """The record of type ``opcode`` that an index of the summary places at ``offset``,
    ``length`` bytes long (the index's length: a damaged length field of the record does not
    matter); _Damaged if there is none or it does not decode exactly (:func:`_decode_exact`;
    a chunk is only decoded: :func:`_decompressed` checks its size and CRC)."""
    if length < 9 or offset < 0 or offset + length > len(buf):
        raise _Damaged(f'the index places it at bytes {offset}..{offset + length}, outside the '
                       'file')
    if buf[offset] != opcode:
        raise _Damaged(f'no {_name(opcode)} record at byte {offset}')
    body = buf[offset + 9:offset + length]
    return _decode(opcode, body) if opcode == Opcode.CHUNK else _decode_exact(opcode, body)


#: Larger uncompressed chunks than this are taken as a damaged header (the writer's are 4 MiB).
_MAX_CHUNK_BYTES = 1 << 30


def _decompressed(chunk: Chunk) -> bytes:
    """The content of a chunk; _Damaged if it does not decompress or its CRC (when set) does not
    match."""
    if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
        raise _Damaged(f'chunk claims {chunk.uncompressed_size} bytes uncompressed')
    try:
        if chunk.compression == 'zstd':
            content = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == 'lz4':
            content = lz4.frame.decompress(chunk.data)
        elif chunk.compression == '':
            content = chunk.data
        else:
            raise _Damaged(f'unknown compression {chunk.compression!r}')
    except (zstandard.ZstdError, RuntimeError, MemoryError, OverflowError) as exc:
        raise _Damaged(f'{chunk.compression} data does not decompress ({exc})') from None
    if len(content) != chunk.uncompressed_size:
        raise _Damaged(f'decompressed to {len(content)} bytes, not {chunk.uncompressed_size}')
    if chunk.uncompressed_crc and zlib.crc32(content) != chunk.uncompressed_crc:
        raise _Damaged('CRC mismatch')
    return content


def _chunk_content(chunk: Chunk) -> tuple[list[McapRecord], list[Message]]:
    """(schema and channel records, messages) inside a chunk; _Damaged if it does not decode or
    its CRC (when set) does not match."""
    return _records(_decompressed(chunk))


def _records(content: bytes) -> tuple[list[McapRecord], list[Message]]:
    """(schema and channel records, messages) of a chunk's content, record by record."""
    records: list[McapRecord] = []
    messages: list[Message] = []
    position, end = 0, len(content)
    unpack_message = _MESSAGE_FIELDS.unpack_from
    while position < end:
        opcode, start, stop = _frame(content, position, end)
        if opcode == Opcode.MESSAGE:
            if stop - start < _MESSAGE_FIELDS.size:
                raise _Damaged(f'message record at byte {position} of the chunk is too short')
            channel_id, sequence, log_time, publish_time = unpack_message(content, start)
            messages.append(Message(channel_id, log_time, publish_time, sequence,
                                    content[start + _MESSAGE_FIELDS.size:stop]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            records.append(_decode(opcode, content[start:stop]))
        position = stop
    return records, messages


# --- complete files ------------------------------------------------------------------------------

@dataclass
class Summary:
    """What the summary section of a complete recording says.

    schemas, channels : by id; statistics : message counts and time range (ns);
    chunk_indexes, attachment_indexes, metadata_indexes : where chunks, attachments and metadata
    records are, in file order;
    metadata : name -> key/value strings of each metadata record (the last one of a name);
    problems : readable-but-damaged parts (a metadata record that does not decode)
    """
    path: Path
    profile: str
    library: str
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunk_indexes: list[ChunkIndex]
    attachment_indexes: list[AttachmentIndex]
    metadata_indexes: list[MetadataIndex]
    metadata: dict[str, dict[str, str]]
    problems: list[str] = field(default_factory=list)

    def type_name(self, channel_id: int) -> str:
        """'pkg/msg/Type' of a channel ('' if it has no schema)."""
        schema = self.schemas.get(self.channels[channel_id].schema_id)
        return schema.name if schema else ''

    def message_counts(self) -> dict[str, int]:
        """topic -> number of messages (from the statistics)."""
        counts = self.statistics.channel_message_counts if self.statistics else {}
        return {c.topic: counts.get(cid, 0) for cid, c in self.channels.items()}


def _refuse_foreign(path: Path, buf, size: int) -> Header:
    if size < len(MAGIC) or buf[:len(MAGIC)] != MAGIC:
        raise RecordingFileError(f'{path}: not an MCAP file (it does not start with the MCAP '
                                 'magic bytes)')
    try:
        opcode, start, stop = _frame(buf, len(MAGIC), size)
        if opcode != Opcode.HEADER:
            raise _Damaged('the first record is not a header')
        header = _decode(opcode, buf[start:stop])
    except _Damaged as exc:
        raise RecordingFileError(f'{path}: damaged MCAP header: {exc}') from None
    if header.profile != PROFILE:
        raise RecordingFileError(f'{path}: an MCAP file of profile {header.profile!r}, not a ROS 2 '
                                 f'recording (profile {PROFILE!r})')
    return header


def read_summary(path: str | os.PathLike) -> Summary:
    """Summary of a complete recording; RecordingFileError for a file that is not one."""
    path = Path(path)
    with _mapped(path) as buf:
        size = len(buf)
        header = _refuse_foreign(path, buf, size)
        footer_at = size - len(MAGIC) - _FOOTER_SIZE
        recover_hint = (f'; `haptic-anatomy recover {path}` rewrites what is readable as a '
                        'complete file')
        if (footer_at < len(MAGIC) or buf[size - len(MAGIC):] != MAGIC
                or buf[footer_at] != Opcode.FOOTER):
            raise RecordingFileError(f'{path}: truncated (no footer at the end: the recording was '
                                     f'not closed, e.g. the recorder was killed){recover_hint}')
        footer = _decode(Opcode.FOOTER, buf[footer_at + 9:footer_at + _FOOTER_SIZE])
        if footer.summary_start == 0:
            raise RecordingFileError(f'{path}: has no summary section{recover_hint}')
        if not len(MAGIC) < footer.summary_start <= footer_at:
            raise RecordingFileError(f'{path}: damaged footer (summary offset '
                                     f'{footer.summary_start} outside the file){recover_hint}')
        if footer.summary_crc and footer.summary_crc != zlib.crc32(
                buf[footer.summary_start:footer_at + 1 + 8 + 16]):
            raise RecordingFileError(f'{path}: damaged summary (CRC mismatch){recover_hint}')
        summary = Summary(path, header.profile, header.library, {}, {}, None, [], [], [], {})
        position = footer.summary_start
        try:
            while position < footer_at:
                opcode, start, stop = _frame(buf, position, footer_at)
                if opcode in _DECODERS:
                    record = _decode(opcode, buf[start:stop])
                    if isinstance(record, Schema):
                        summary.schemas[record.id] = record
                    elif isinstance(record, Channel):
                        summary.channels[record.id] = record
                    elif isinstance(record, Statistics):
                        summary.statistics = record
                    elif isinstance(record, ChunkIndex):
                        summary.chunk_indexes.append(record)
                    elif isinstance(record, AttachmentIndex):
                        summary.attachment_indexes.append(record)
                    elif isinstance(record, MetadataIndex):
                        summary.metadata_indexes.append(record)
                position = stop
        except _Damaged as exc:
            raise RecordingFileError(f'{path}: damaged summary: {exc}{recover_hint}') from None
        for index in summary.metadata_indexes:
            try:
                record = _record_at(buf, index.offset, index.length, Opcode.METADATA)
                summary.metadata[record.name] = record.metadata
            except _Damaged as exc:
                summary.problems.append(f'metadata {index.name!r}: {exc}')
    return summary


def _read_indexed(summary: Summary, index: MetadataIndex | AttachmentIndex, opcode: int):
    with _mapped(summary.path) as buf:
        try:
            return _record_at(buf, index.offset, index.length, opcode)
        except _Damaged as exc:
            raise RecordingFileError(f'{summary.path}: {_name(opcode)} {index.name!r}: '
                                     f'{exc}') from None


def read_metadata(summary: Summary, index: MetadataIndex) -> Metadata:
    """A metadata record of a complete recording; RecordingFileError if it does not decode."""
    return _read_indexed(summary, index, Opcode.METADATA)


def read_attachment(summary: Summary, index: AttachmentIndex) -> Attachment:
    """An attachment of a complete recording; RecordingFileError if it does not decode or its
    CRC does not match."""
    return _read_indexed(summary, index, Opcode.ATTACHMENT)


def attachment_named(summary: Summary, name: str) -> bytes | None:
    """The data of the attachment called ``name`` (the first, if several), None if there is none;
    RecordingFileError as :func:`read_attachment`."""
    for index in summary.attachment_indexes:
        if name and index.name == name:
            return read_attachment(summary, index).data
    return None


def session_metadata(summary: Summary) -> dict[str, str]:
    """The ``haptic_anatomy_session`` record of a workstation session of this software's
    ``session_format``; RecordingFileError for a file without one (not recorded by the
    ``session_recorder``) or of another format (an older or newer version)."""
    session = summary.metadata.get(SESSION_METADATA)
    if session is None:
        raise RecordingFileError(f'{summary.path}: not a workstation session (no '
                                 f'{SESSION_METADATA!r} metadata: not recorded by the '
                                 f'session_recorder)')
    found = session.get('session_format')
    if found != SESSION_FORMAT:
        version = session.get('software_version', 'unknown')
        raise RecordingFileError(
            f'{summary.path}: session format {found or "absent"} (recorded by haptic_anatomy '
            f'{version}); this software reads session format {SESSION_FORMAT} only: the file '
            'lacks what re-simulation and grading need (older recordings can still be replayed)')
    return session


def recorded_parameters(summary: Summary, node: str) -> dict[str, Any]:
    """Parameters a session recorded of the node whose name (last component) is ``node``
    (name -> value); RecordingFileError if there are none or several such nodes."""
    found = [name for name in summary.metadata if name.startswith(PARAMETERS_METADATA)
             and name.rsplit('/', 1)[-1] == node]
    if len(found) != 1:
        raise RecordingFileError(
            f'{summary.path}: {"no" if not found else "several"} recorded parameters of a node '
            f'{node!r} ({", ".join(found) or "the recorder did not see it: was it running?"})')
    try:
        return {name: json.loads(text) for name, text in summary.metadata[found[0]].items()}
    except json.JSONDecodeError as exc:
        raise RecordingFileError(f'{summary.path}: metadata {found[0]!r} is not JSON '
                                 f'({exc})') from None


def recorded_losses(summary: Summary,
                    on_problem: Callable[[str], None]) -> dict[str, RecordedLoss] | None:
    """topic -> the messages the recorder lost of it (gaps in its publishers' sequence numbers,
    :mod:`.losses`), for every topic it recorded; None for a file without the record (a recorder
    older than it, or not the session_recorder). A topic whose entry does not read is reported to
    ``on_problem`` (with the file's name) and left out."""
    found = summary.metadata.get(LOSSES_METADATA)
    if found is None:
        return None
    return parse_record(found, lambda problem: on_problem(f'{summary.path.name}: {problem}'))


def topic_channels(summary: Summary, names: Iterable[str],
                   optional: Iterable[str] = ()) -> dict[str, Channel]:
    """name -> channel of each of ``names`` and of those of ``optional`` that are recorded,
    matched by the topic's last name component (so that a namespaced workstation matches);
    RecordingFileError naming the topics of ``names`` that are not recorded."""
    by_name: dict[str, list[Channel]] = {}
    for channel in summary.channels.values():
        by_name.setdefault(channel.topic.rsplit('/', 1)[-1], []).append(channel)
    names = list(names)
    missing = [n for n in names if n not in by_name]
    if missing:
        present = sorted(c.topic for c in summary.channels.values())
        raise RecordingFileError(f'{summary.path}: no topic {", ".join(missing)} in the '
                                 f'recording (it has {", ".join(present) or "no topics"})')
    names += [n for n in optional if n in by_name]
    several = [n for n in names if len(by_name[n]) > 1]
    if several:
        raise RecordingFileError(f'{summary.path}: several topics named {", ".join(several)}')
    return {n: by_name[n][0] for n in names}


def offered_qos(summary: Summary, channel: Channel) -> list[dict]:
    """The publishers' QoS profiles recorded with a channel (rosbag2 ``offered_qos_profiles``)."""
    try:
        return parse_qos_profiles(channel.metadata.get('offered_qos_profiles', ''))
    except ValueError as exc:
        raise RecordingFileError(f'{summary.path}: topic {channel.topic}: {exc}') from None


def select_channels(summary: Summary, topics: Iterable[str] | None = None) -> dict[int, Channel]:
    """Channels to play: those of ``topics`` (all must be in the file), or, by default, all of a
    file that holds at least one of the workstation's topics (:data:`WORKSTATION_TOPICS`, matched
    by their last name component). RecordingFileError otherwise."""
    by_topic = {c.topic: c for c in summary.channels.values()}
    if topics is not None:
        topics = list(topics)
        missing = [t for t in topics if t not in by_topic]
        if missing:
            raise RecordingFileError(f'{summary.path}: no topic {", ".join(missing)} in the '
                                     f'recording (it has {", ".join(sorted(by_topic)) or "none"})')
        return {by_topic[t].id: by_topic[t] for t in topics}
    names = {t.rsplit('/', 1)[-1] for t in WORKSTATION_TOPICS}
    if not any(t.rsplit('/', 1)[-1] in names for t in by_topic):
        raise RecordingFileError(f'{summary.path}: none of the workstation\'s topics '
                                 f'({", ".join(WORKSTATION_TOPICS)}) is in the recording (it has '
                                 f'{", ".join(sorted(by_topic)) or "no topics"})')
    return dict(summary.channels)


def _unreadable(summary: Summary, index: ChunkIndex, exc: Exception,
                on_problem: Callable[[str], None] | None) -> None:
    """Report a chunk that does not decode to ``on_problem``; RecordingFileError without one."""
    problem = (f'{summary.path}: chunk at byte {index.chunk_start_offset} (log times '
               f'{index.message_start_time}..{index.message_end_time} ns) is unreadable ({exc}); '
               'its messages are skipped')
    if on_problem is None:
        raise RecordingFileError(problem) from None
    on_problem(problem)


def iter_messages(summary: Summary, channel_ids: Iterable[int] | None = None,
                  on_problem: Callable[[str], None] | None = None) -> Iterator[Message]:
    """Messages of a complete recording in log-time order (file order among equal times).

    channel_ids : only these channels (default: all)
    on_problem : called with a message for each chunk that does not decode; its messages are
        skipped and the others still come (default: raise RecordingFileError)
    """
    if not summary.chunk_indexes and summary.statistics and summary.statistics.message_count:
        raise RecordingFileError(f'{summary.path}: its messages are not in indexed chunks; '
                                 f'`haptic-anatomy recover {summary.path}` rewrites it so')
    wanted = set(summary.channels if channel_ids is None else channel_ids)
    chunks = sorted((c for c in summary.chunk_indexes
                     if not c.message_index_offsets or wanted & set(c.message_index_offsets)),
                    key=lambda c: (c.message_start_time, c.chunk_start_offset))
    order = itertools.count()
    heap: list[tuple[int, int, Message]] = []
    with _mapped(summary.path) as buf:
        next_chunk = 0
        while next_chunk < len(chunks) or heap:
            while next_chunk < len(chunks) and (
                    not heap or chunks[next_chunk].message_start_time <= heap[0][0]):
                index = chunks[next_chunk]
                next_chunk += 1
                try:
                    _, messages = _chunk_content(_record_at(buf, index.chunk_start_offset,
                                                            index.chunk_length, Opcode.CHUNK))
                except _Damaged as exc:
                    _unreadable(summary, index, exc, on_problem)
                    continue
                for message in messages:
                    if message.channel_id in wanted:
                        heapq.heappush(heap, (message.log_time, next(order), message))
            if heap:
                yield heapq.heappop(heap)[2]


class ChannelMessages(NamedTuple):
    """The messages of one channel in log-time order (file order among equal times): log and
    publish times (n,) int64 ns, sequence numbers (n,) int64, and their CDR bytes."""
    log_times: np.ndarray
    publish_times: np.ndarray
    sequences: np.ndarray
    data: list[bytes]


#: The fixed fields of a message record (opcode, length, channel, sequence, log and publish
#: times), as numpy reads them.
_MESSAGE_RECORD = np.dtype([('opcode', 'u1'), ('length', '<u8'), ('channel', '<u2'),
                            ('sequence', '<u4'), ('log_time', '<u8'), ('publish_time', '<u8')])


def _indexed(buf, index: ChunkIndex, content: bytes, channel_ids: list[int]
             ) -> dict[int, tuple[np.ndarray, list[bytes]]] | None:
    """channel -> (record fields (n,) _MESSAGE_RECORD, data) of a chunk's messages of these
    channels, found through its message indexes; None if it has none, or if one does not point
    at message records of its channel."""
    if not index.message_index_offsets:
        return None
    records = np.frombuffer(content, np.uint8)
    columns = np.arange(_MESSAGE_RECORD.itemsize)
    out = {}
    for channel_id in channel_ids:
        if channel_id not in index.message_index_offsets:
            out[channel_id] = (np.zeros(0, _MESSAGE_RECORD), [])
            continue
        try:
            opcode, start, stop = _frame(buf, index.message_index_offsets[channel_id], len(buf))
        except _Damaged:
            return None
        if opcode != Opcode.MESSAGE_INDEX or stop - start < 6:
            return None
        channel, length = struct.unpack_from('<HI', buf, start)
        if channel != channel_id or length % 16 or start + 6 + length != stop:
            return None
        entries = np.frombuffer(buf[start + 6:stop], '<u8').reshape(-1, 2)
        offsets = entries[np.argsort(entries[:, 0], kind='stable'), 1]
        if len(offsets) and offsets.max() > len(content) - _MESSAGE_RECORD.itemsize:
            return None
        offsets = offsets.astype(np.int64)
        head = records[offsets[:, None] + columns].view(_MESSAGE_RECORD).ravel()
        ends = offsets + 9 + head['length'].astype(np.int64)
        if ((head['opcode'] != Opcode.MESSAGE) | (head['channel'] != channel_id)
                | (head['length'] < _MESSAGE_FIELDS.size) | (ends > len(content))).any():
            return None
        starts = offsets + _MESSAGE_RECORD.itemsize
        out[channel_id] = (head, [content[a:b] for a, b in zip(starts.tolist(), ends.tolist())])
    return out


def read_channels(summary: Summary, channel_ids: Iterable[int],
                  on_problem: Callable[[str], None] | None = None) -> dict[int, ChannelMessages]:
    """The messages of some channels of a complete recording, channel by channel: for analyses
    of long sessions (several times faster than :func:`iter_messages` for millions of messages).

    The message indexes of each chunk locate these channels' records, which numpy reads; a
    chunk without usable indexes is parsed record by record. on_problem: as for
    :func:`iter_messages` (a chunk that does not decode is skipped and reported, or raises
    RecordingFileError).
    """
    wanted = sorted(set(channel_ids))
    parts: dict[int, list[tuple[np.ndarray, list[bytes]]]] = {c: [] for c in wanted}
    chunks = sorted((c for c in summary.chunk_indexes
                     if not c.message_index_offsets or set(wanted) & set(c.message_index_offsets)),
                    key=lambda c: (c.message_start_time, c.chunk_start_offset))
    with _mapped(summary.path) as buf:
        for index in chunks:
            try:
                content = _decompressed(_record_at(buf, index.chunk_start_offset,
                                                   index.chunk_length, Opcode.CHUNK))
            except _Damaged as exc:
                _unreadable(summary, index, exc, on_problem)
                continue
            found = _indexed(buf, index, content, wanted)
            if found is None:
                try:
                    _, messages = _records(content)
                except _Damaged as exc:
                    _unreadable(summary, index, exc, on_problem)
                    continue
                found = {}
                for channel_id in wanted:
                    mine = [m for m in messages if m.channel_id == channel_id]
                    head = np.zeros(len(mine), _MESSAGE_RECORD)
                    for name in ('sequence', 'log_time', 'publish_time'):
                        head[name] = [getattr(m, name) for m in mine]
                    found[channel_id] = (head, [m.data for m in mine])
            for channel_id, part in found.items():
                parts[channel_id].append(part)
    result = {}
    for channel_id, pieces in parts.items():
        head = np.concatenate([h for h, _ in pieces]) if pieces else np.zeros(0, _MESSAGE_RECORD)
        data = [d for _, ds in pieces for d in ds]
        order = np.argsort(head['log_time'], kind='stable')
        if np.any(np.diff(order) != 1):
            head, data = head[order], [data[i] for i in order.tolist()]
        result[channel_id] = ChannelMessages(head['log_time'].astype(np.int64),
                                             head['publish_time'].astype(np.int64),
                                             head['sequence'].astype(np.int64), data)
    return result
