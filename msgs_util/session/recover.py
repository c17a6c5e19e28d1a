"""Recovery of a session file whose recorder was killed or whose disk was damaged.

``haptic-anatomy recover FILE [-o OUT]`` reads FILE record by record (:func:`.scan.scan`), keeps
every chunk that decodes, skips (and reports) every one that does not, stops where the file is cut
off, and writes what it kept to OUT (default ``FILE-stem.recovered.mcap``) as a complete recording:
the same schemas, channels, metadata, attachments and chunk boundaries, with indexes, statistics
and summary. FILE itself is never modified.

Schemas, channels, metadata and attachments come from an intact summary where there is one, else
from the scan; a schema, channel or QoS text that the scan finds damaged is reported and mended
(docs/sessions.md says how and why).
"""
from __future__ import annotations

import argparse
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Metadata, Schema

from . import reading
from .definitions import DefinitionError, check_definition, installed_type, message_definition
from .layout import ROSBAG2_METADATA, SCHEMA_ENCODING
from .reading import Message, RecordingFileError, Summary
from .recording import RecordingStopped, SessionWriter
from .scan import ChunkContent, ScanEnd, Unreadable, scan


@dataclass
class RecoveryReport:
    """What :func:`recover` kept and lost. Counts of messages and chunks; bytes. ``from_summary``:
    schemas, channels, metadata and attachments were taken through the source's summary."""
    source: Path
    output: Path
    messages: int = 0
    chunks: int = 0
    lost_chunks: int = 0
    lost_messages: int = 0
    unreadable_bytes: int = 0
    source_complete: bool = False
    from_summary: bool = False
    problems: list[str] = field(default_factory=list)


def default_output(source: Path) -> Path:
    """``DIR/NAME.recovered.mcap`` for ``DIR/NAME.mcap``."""
    return source.with_name(f'{source.stem}.recovered.mcap')


def _installed_definition(type_name: str) -> bytes | None:
    """The definition of ``type_name`` installed here, as a schema's data; None if there is none."""
    try:
        return message_definition(type_name).encode()
    except DefinitionError:
        return None


class _Rewriter:
    """Writes what is kept into the new file, mapping the schema and channel ids of the source onto
    those of the new file."""

    def __init__(self, writer: SessionWriter, report: RecoveryReport):
        self.writer, self.report = writer, report
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, int] = {}
        self.orphans: Counter[int] = Counter()  # messages of channels whose record is lost
        self.scan_metadata = self.scan_attachments = True    # else the summary's are taken

    def report_orphans(self) -> None:
        for channel_id, count in sorted(self.orphans.items()):
            self.report.lost_messages += count
            self.report.problems.append(f'{count} messages of channel {channel_id} are lost: '
                                        'its channel record is lost')

    def summary(self, summary: Summary) -> None:
        """The schemas, channels, metadata and attachments of an intact summary (those it lacks
        come from the scan: a writer may leave schemas and channels out of the summary, or
        write no metadata or attachment index)."""
        self.report.from_summary = True
        self.scan_metadata = not summary.metadata_indexes
        self.scan_attachments = not summary.attachment_indexes
        for schema_id in sorted(summary.schemas):
            self.schema(summary.schemas[schema_id])
        for channel_id in sorted(summary.channels):
            self.channel(summary.channels[channel_id])
        for index in summary.metadata_indexes:
            self.copied(reading.read_metadata, summary, index)
        for index in summary.attachment_indexes:
            self.copied(reading.read_attachment, summary, index)

    def copied(self, read, summary: Summary, index) -> None:
        """The metadata record or attachment of ``index``, read by ``read``, into the new file."""
        try:
            self.copy(read(summary, index))
        except RecordingFileError as exc:
            self.report.problems.append(f'{exc}; not copied')

    def record(self, record) -> None:
        """A record of the data section (schemas and channels the new file has, and metadata
        and attachments where the summary indexes them, are not taken again)."""
        if isinstance(record, Schema):
            if record.id not in self.schemas:  # rosbag2 repeats them in every chunk
                self.schema(self.checked(record))
        elif isinstance(record, Channel):
            self.channel(record)
        elif ((isinstance(record, Metadata) and self.scan_metadata)
              or (isinstance(record, Attachment) and self.scan_attachments)):
            self.copy(record)

    def copy(self, record: Metadata | Attachment) -> None:
        """A metadata record or an attachment into the new file (rosbag2's metadata is written
        anew by the writer)."""
        if isinstance(record, Metadata):
            if record.name != ROSBAG2_METADATA:
                self.writer.add_metadata(record.name, record.metadata)
        else:
            self.writer.add_attachment(record.name, record.media_type, record.data,
                                       log_time=record.log_time, create_time=record.create_time)

    def checked(self, schema: Schema) -> Schema:
        """A schema of the data section whose text is a message definition, or else the
        definition installed here (reported; as it is if there is none)."""
        if schema.encoding != SCHEMA_ENCODING:
            return schema
        try:
            check_definition(schema.name, schema.data.decode())
            return schema
        except UnicodeDecodeError:
            problem = f'definition of {schema.name} is not UTF-8 text'
        except DefinitionError as exc:
            problem = str(exc)
        data = _installed_definition(schema.name)
        if data is None:
            self.report.problems.append(f'{problem}; copied as it is (the type is not installed '
                                        'here)')
            return schema
        self.report.problems.append(f'{problem}; replaced by the definition installed here')
        return Schema(id=schema.id, name=schema.name, encoding=schema.encoding, data=data)

    def schema(self, schema: Schema) -> None:
        self.schemas[schema.id] = self.writer.add_schema(schema.name, schema.encoding, schema.data)

    def channel(self, channel: Channel) -> None:
        if channel.id in self.channels:
            return
        schema_id = self.schemas.get(channel.schema_id, 0)
        if channel.schema_id and not schema_id:
            schema_id = self.installed_schema(channel)
        try:
            self.channels[channel.id] = self.writer.add_channel(
                channel.topic, schema_id, channel.metadata, channel.message_encoding)
        except ValueError as exc:  # its offered_qos_profiles
            self.report.problems.append(f'{exc}; written without it')
            metadata = {k: v for k, v in channel.metadata.items() if k != 'offered_qos_profiles'}
            self.channels[channel.id] = self.writer.add_channel(
                channel.topic, schema_id, metadata, channel.message_encoding)

    def installed_schema(self, channel: Channel) -> int:
        """For a channel whose schema is lost: the installed definition of its type, found by its
        ``topic_type_hash``, as its schema (reported); 0 (written without one) if there is none."""
        type_name = installed_type(channel.metadata.get('topic_type_hash', ''))
        data = _installed_definition(type_name) if type_name else None
        if data is None:
            self.report.problems.append(f'channel {channel.topic}: its schema is lost; written '
                                        'without one')
            return 0
        self.report.problems.append(f'channel {channel.topic}: its schema is lost; the definition '
                                    f'of {type_name} installed here (the type of its '
                                    'topic_type_hash) is written instead')
        return self.writer.add_schema(type_name, SCHEMA_ENCODING, data)

    def message(self, message: Message) -> None:
        channel = self.channels.get(message.channel_id)
        if channel is None:
            self.orphans[message.channel_id] += 1
            return
        self.writer.add_message(channel, message.log_time, message.publish_time, message.data,
                                message.sequence)
        self.report.messages += 1

    def chunk(self, chunk: ChunkContent) -> None:
        for record in chunk.records:  # records inside chunks (as rosbag2 writes them)
            self.record(record)
        for message in chunk.messages:
            self.message(message)
        self.writer.flush_chunk()  # keep the chunk boundaries of the source
        self.report.chunks += 1

    def unreadable(self, item: Unreadable) -> None:
        report = self.report
        report.unreadable_bytes += item.length
        what = (f'{item.record} record at byte {item.offset} ({item.length} bytes) is'
                if item.record else f'{item.length} bytes at byte {item.offset} are')
        if item.record == 'chunk' or item.messages:  # message indexes follow a lost chunk
            report.lost_chunks += 1
            report.lost_messages += item.messages
            outcome = f'{item.messages or "its"} messages are lost'
        elif item.record == 'message index':
            outcome = 'no message is lost with it (they are read from their chunk)'
        elif item.record in ('schema', 'channel', 'metadata', 'attachment'):
            outcome = ('taken through the summary instead' if report.from_summary
                       else f'that {item.record} is lost')
        else:
            outcome = 'what it held is lost'
        report.problems.append(f'{what} unreadable ({item.reason}); {outcome}')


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
    items = scan(source)
    next(items)  # the header: refuses a file that is not a ROS 2 MCAP file before writing
    try:
        summary = reading.read_summary(source)
    except RecordingFileError:  # cut off, or its summary is damaged
        summary = None
    try:
        # chunks end where the source's chunks end; messages outside chunks are chunked by size
        writer = SessionWriter(output, chunk_period_s=float('inf'), fsync=False)
    except OSError as exc:
        raise RecordingFileError(f'{output}: cannot create: {exc.strerror or exc}') from None
    try:
        rewriter = _Rewriter(writer, report)
        if summary is not None:
            rewriter.summary(summary)
        for item in items:
            if isinstance(item, ChunkContent):
                rewriter.chunk(item)
            elif isinstance(item, Message):
                rewriter.message(item)
            elif isinstance(item, Unreadable):
                rewriter.unreadable(item)
            elif isinstance(item, ScanEnd):
                report.source_complete = item.complete
                report.unreadable_bytes += item.discarded
                if item.discarded:
                    report.problems.append(f'the file ends in an incomplete record at byte '
                                           f'{item.offset} ({item.reason}); its last '
                                           f'{item.discarded} bytes are dropped')
                elif not item.complete:
                    report.problems.append(f'the file is cut off after its last complete record, '
                                           f'at byte {item.offset}')
                elif summary is None:
                    report.problems.append('it has no readable summary: schemas, channels, '
                                           'metadata and attachments are taken from the data '
                                           'section')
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
    if report.from_summary:
        state += ', read through its summary'
    print(f'{report.source} ({state}): kept {report.messages} messages in {report.chunks} chunks; '
          f'lost {report.lost_chunks} chunks ({report.lost_messages} indexed messages) and '
          f'{report.unreadable_bytes} unreadable bytes')
    for problem in report.problems:
        print(f'  {problem}')
    print(f'written to {report.output}')
    return 0
