"""The damage scan: a session file that may be truncated or damaged, walked record by record.

:func:`scan` reads without the summary, for ``haptic-anatomy recover``: it yields each readable
record and chunk, each unreadable one (it resumes at the next record it can find), and where the
readable part ends. Offsets and lengths are in bytes from the start of the file.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.opcode import Opcode
from mcap.records import McapRecord

from .layout import MAGIC
from .reading import (_MESSAGE_FIELDS, Message, _chunk_content, _Damaged, _decode, _decode_exact,
                      _frame, _mapped, _name, _refuse_foreign)

#: Records a data section holds (besides private ones, opcodes 0x80 and up; a footer ends one that
#: has no DataEnd record).
_DATA_SECTION_OPCODES = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
                                   Opcode.MESSAGE_INDEX, Opcode.ATTACHMENT, Opcode.METADATA,
                                   Opcode.DATA_END, Opcode.FOOTER})
#: Those :func:`scan` resumes at after damage: all but messages (a record inside an uncompressed
#: chunk is a message) and the footer.
_RESUME_OPCODES = np.array(sorted(_DATA_SECTION_OPCODES - {Opcode.MESSAGE, Opcode.FOOTER}),
                           np.uint8)
_KNOWN_OPCODE_ARRAY = np.array(sorted(int(op) for op in Opcode), np.uint8)
#: Bytes that :func:`_next_record_start` sifts at once.
_RESUME_WINDOW = 1 << 20


@dataclass
class ChunkContent:
    """A chunk that decodes: its schema/channel records and messages, in file order."""
    offset: int
    records: list[McapRecord]
    messages: list[Message]


@dataclass
class Unreadable:
    """A record (or a stretch of bytes) that does not decode: ``record`` is the kind it claims to
    be ('chunk', 'message index', 'schema', ...; '' if its type byte is not one of a data
    section); ``messages``: how many the message indexes that follow it list (a lost chunk's;
    0 if they are gone too)."""
    offset: int
    length: int
    reason: str
    record: str
    messages: int = 0


@dataclass
class ScanEnd:
    """Where the readable data section ends: at ``offset``; ``complete`` if at a DataEnd or
    footer record, else ``reason`` says why (truncated, damaged) and ``discarded`` bytes follow."""
    offset: int
    complete: bool
    reason: str
    discarded: int


def _lengths(data: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The length fields (n,) uint64 of the record headers at offsets ``at`` (n,) of ``data``."""
    return data[at[:, None] + np.arange(1, 9)].view('<u8').ravel()


def _next_record_start(buf, after: int, size: int) -> int | None:
    """Offset of the first record after ``after`` that :func:`scan` can resume at: one of
    _RESUME_OPCODES whose body decodes exactly (:func:`.reading._decode_exact`), followed by the
    header of a record of a known type, by a header cut off at the end of the file, or by the end
    itself. None if there is none. Numpy sifts the candidates a window at a time."""
    data = np.frombuffer(buf, np.uint8)
    last = size - 9  # the last offset a record header fits at
    for first in range(after + 1, last + 1, _RESUME_WINDOW):
        window = data[first:min(first + _RESUME_WINDOW, last + 1)]
        at = first + np.flatnonzero(np.isin(window, _RESUME_OPCODES))
        lengths = _lengths(data, at)
        fits = lengths <= (last - at).astype(np.uint64)
        at = at[fits]
        ends = at + 9 + lengths[fits].astype(np.int64)
        whole = ends <= last  # another header fits after it
        follows = ~whole
        after_ends = ends[whole]
        follows[whole] = (np.isin(data[after_ends], _KNOWN_OPCODE_ARRAY)
                          & (_lengths(data, after_ends) <= (last - after_ends).astype(np.uint64)))
        for start, stop in zip(at[follows].tolist(), ends[follows].tolist()):
            try:
                _decode_exact(buf[start], buf[start + 9:stop])
            except _Damaged:
                continue
            return start
    return None


def _scanned(buf, opcode: int, start: int, stop: int) -> McapRecord | Message | int | None:
    """What :func:`scan` makes of a record: a Message; for a message index, the number of its
    entries (checked by arithmetic, as :func:`.reading._indexed` does: decoding each entry cost
    most of a scan); a chunk decoded (:func:`.reading._chunk_content` checks its size and CRC);
    any other record decoded exactly; None for a private one. _Damaged if it does not decode or
    does not belong in a data section."""
    if opcode >= 0x80:
        return None
    if opcode not in _DATA_SECTION_OPCODES:
        raise _Damaged(f'a record of type 0x{opcode:02x} does not belong in a data section')
    if opcode == Opcode.MESSAGE_INDEX:
        length = struct.unpack_from('<HI', buf, start)[1] if stop - start >= 6 else -1
        if length < 0 or length % 16 or start + 6 + length != stop:
            raise _Damaged('message index record does not match its own fields (a length in it '
                           'is damaged)')
        return length // 16
    if opcode == Opcode.CHUNK:
        return _decode(opcode, buf[start:stop])
    if opcode != Opcode.MESSAGE:
        return _decode_exact(opcode, buf[start:stop])
    if stop - start < _MESSAGE_FIELDS.size:
        raise _Damaged('message record is too short')
    channel_id, sequence, log_time, publish_time = _MESSAGE_FIELDS.unpack_from(buf, start)
    return Message(channel_id, log_time, publish_time, sequence,
                   buf[start + _MESSAGE_FIELDS.size:stop])


def scan(path: str | os.PathLike) -> Iterator[McapRecord | Message | ChunkContent | Unreadable
                                              | ScanEnd]:
    """Walk a recording record by record, as far as it is readable, without its summary.

    Yields the Header first, then in file order Schema, Channel, Metadata and Attachment records,
    a ChunkContent per readable chunk, a Message per message outside chunks, an Unreadable per
    record or stretch of bytes that does not decode, and a ScanEnd last. Records have no CRC (but
    for chunks and attachments): each must encode back to its own bytes. After damage the scan
    resumes at the next record (of any kind but a message) it can find, so that a damaged record
    costs only itself. RecordingFileError if the file is not a ROS 2 MCAP file at all.
    """
    path = Path(path)
    with _mapped(path) as buf:
        size = len(buf)
        header = _refuse_foreign(path, buf, size)
        yield header
        _, _, position = _frame(buf, len(MAGIC), size)
        lost: Unreadable | None = None
        while True:
            try:
                opcode, start, stop = _frame(buf, position, size)
                item = _scanned(buf, opcode, start, stop)
            except _Damaged as exc:
                if lost is not None:
                    yield lost
                resume = _next_record_start(buf, position, size)
                if resume is None:
                    yield ScanEnd(position, False, str(exc), size - position)
                    return
                claimed = buf[position]
                lost = Unreadable(position, resume - position, str(exc),
                                  _name(claimed) if claimed in _DATA_SECTION_OPCODES else '')
                position = resume
                continue
            if opcode == Opcode.MESSAGE_INDEX:
                if lost is not None:
                    lost.messages += item
                position = stop
                continue
            if lost is not None:
                yield lost
                lost = None
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                yield ScanEnd(position, True, 'end of the data section', 0)
                return
            if opcode == Opcode.CHUNK:
                try:
                    records, messages = _chunk_content(item)
                except _Damaged as exc:
                    lost = Unreadable(position, stop - position, str(exc), 'chunk')
                else:
                    yield ChunkContent(position, records, messages)
            elif item is not None:
                yield item
            position = stop
