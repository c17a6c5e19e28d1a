"""Recovery of a session file whose recorder was killed or whose disk was damaged.

``haptic-anatomy recover FILE [-o OUT]`` reads FILE record by record (:func:`.reading.scan`), keeps
every chunk that decodes, skips (and reports) every one that does not, stops where the file is cut
off, and writes what it kept to OUT (default ``FILE-stem.recovered.mcap``) as a complete recording:
the same schemas, channels, metadata, attachments and chunk boundaries, with indexes, statistics
and summary. FILE itself is never modified. A complete file may be recovered too (its corrupt
chunks are then dropped).
"""
from __future__ import annotations

import argparse
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Metadata, Schema

from . import reading
from .reading import ChunkContent, LostChunk, Message, RecordingFileError, ScanEnd
from .recording import ROSBAG2_METADATA, RecordingStopped, SessionWriter


@dataclass
class RecoveryReport:
    """What :func:`recover` kept and lost. Counts of messages and chunks; bytes."""
    source: Path
    output: Path
    messages: int = 0
    chunks: int = 0
    lost_chunks: int = 0
    lost_messages: int = 0
    unreadable_bytes: int = 0
    source_complete: bool = False
    problems: list[str] = field(default_factory=list)


def default_output(source: Path) -> Path:
    """``DIR/NAME.recovered.mcap`` for ``DIR/NAME.mcap``."""
    return source.with_name(f'{source.stem}.recovered.mcap')


class _Rewriter:
    """Maps the schema and channel ids of the source onto those of the new file."""

    def __init__(self, writer: SessionWriter, report: RecoveryReport):
        self.writer, self.report = writer, report
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, int] = {}
        self.orphans: Counter[int] = Counter()  # messages of channels whose record is lost

    def report_orphans(self) -> None:
        for channel_id, count in sorted(self.orphans.items()):
            self.report.lost_messages += count
            self.report.problems.append(f'{count} messages of channel {channel_id} are lost: '
                                        'its channel record is lost')

    def record(self, record) -> None:
        if isinstance(record, Schema) and record.id not in self.schemas:
            self.schemas[record.id] = self.writer.add_schema(record.name, record.encoding,
                                                             record.data)
        elif isinstance(record, Channel) and record.id not in self.channels:
            if record.schema_id and record.schema_id not in self.schemas:
                self.report.problems.append(f'channel {record.topic}: its schema is lost; '
                                            'written without one')
            self.channels[record.id] = self.writer.add_channel(
                record.topic, self.schemas.get(record.schema_id, 0), record.metadata,
                record.message_encoding)
        elif isinstance(record, Metadata) and record.name != ROSBAG2_METADATA:
            self.writer.add_metadata(record.name, record.metadata)  # rosbag2's is rewritten
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.name, record.media_type, record.data,
                                       log_time=record.log_time, create_time=record.create_time)

    def message(self, message: Message) -> None:
        channel = self.channels.get(message.channel_id)
        if channel is None:
            self.orphans[message.channel_id] += 1
            return
        self.writer.add_message(channel, message.log_time, message.publish_time, message.data,
                                message.sequence)
        self.report.messages += 1

    def chunk(self, chunk: ChunkContent) -> None:
        for record in chunk.records:
            self.record(record)
        for message in chunk.messages:
            self.message(message)
        self.writer.flush_chunk()  # keep the chunk boundaries of the source
        self.report.chunks += 1


def recover(source: str | os.PathLike, output: str | os.PathLike | None = None) -> RecoveryReport:
    """Rewrite ``source`` as a complete recording at ``output`` (see the module docstring).

    Raises RecordingFileError (an InputError) if ``source`` is not a ROS 2 MCAP file, if
    ``output`` exists or is ``source``, or if nothing in ``source`` is readable; no output file is
    left behind then.
    """
    source = Path(source)
    output = default_output(source) if output is None else Path(output)
    if output.exists():
        if output.resolve() == source.resolve():
            raise RecordingFileError(f'{output}: the recovered file must not replace the source')
        raise RecordingFileError(f'{output}: exists; choose another output with -o')
    report = RecoveryReport(source, output)
    items = reading.scan(source)
    next(items)  # the header: refuses a file that is not a ROS 2 MCAP file before writing
    try:
        # chunks end where the source's chunks end; messages outside chunks are chunked by size
        writer = SessionWriter(output, chunk_period_s=float('inf'), fsync=False)
    except OSError as exc:
        raise RecordingFileError(f'{output}: cannot create: {exc.strerror or exc}') from None
    try:
        rewriter = _Rewriter(writer, report)
        for item in items:
            if isinstance(item, ChunkContent):
                rewriter.chunk(item)
            elif isinstance(item, Message):
                rewriter.message(item)
            elif isinstance(item, LostChunk):
                report.lost_chunks += 1
                report.lost_messages += item.messages
                report.unreadable_bytes += item.length
                report.problems.append(f'{item.length} bytes at byte {item.offset} are unreadable '
                                       f'({item.reason}); {item.messages or "their"} messages '
                                       'are lost')
            elif isinstance(item, ScanEnd):
                report.source_complete = item.complete
                report.unreadable_bytes += item.discarded
                if not item.complete:
                    report.problems.append(f'the file ends in an incomplete record at byte '
                                           f'{item.offset} ({item.reason}); its last '
                                           f'{item.discarded} bytes are dropped')
            else:
                rewriter.record(item)
        rewriter.report_orphans()
        if report.messages == 0 and (report.lost_chunks or not report.source_complete):
            raise RecordingFileError(f'{source}: no readable message in it ('
                                     + '; '.join(report.problems or ['no chunk']) + ')')
        writer.close()
    except RecordingStopped as exc:  # the output's disk is full: the source is still intact
        writer.discard()
        raise RecordingFileError(f'{exc}; {output} removed, {source} is unchanged') from None
    except BaseException:
        writer.discard()
        raise
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('file', type=Path, help='session file (.mcap), e.g. cut off by a crash')
    parser.add_argument('-o', '--output', type=Path,
                        help='where to write the complete file (default: FILE-stem.recovered.mcap)')


def run(args: argparse.Namespace) -> int:
    report = recover(args.file, args.output)
    state = 'complete' if report.source_complete else 'cut off'
    print(f'{report.source} ({state}): kept {report.messages} messages in {report.chunks} chunks; '
          f'lost {report.lost_chunks} chunks ({report.lost_messages} indexed messages) and '
          f'{report.unreadable_bytes} unreadable bytes')
    for problem in report.problems:
        print(f'  {problem}')
    print(f'written to {report.output}')
    return 0
