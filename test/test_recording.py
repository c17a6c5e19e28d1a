"""Session files: rosbag2's layout read back by independent readers (rosbags, mcap-ros2, rclpy),
recovery of cut-off and corrupt files, refusal of foreign ones, a full disk (a real file-size limit
in a child process)."""
from __future__ import annotations

import importlib
import json
import re
import resource
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped, WrenchStamped
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from sensor_msgs.msg import PointCloud2
from support import pose_stamped, wrench_stamped

from msgs_util.convert import point_cloud
from msgs_util.session import reading, recover as recover_mod
from msgs_util.session.definitions import (DEFINITION_SEPARATOR, DefinitionError, check_definition,
                                           message_class, message_definition)
from msgs_util.session.layout import LOSSES_METADATA, SESSION_METADATA
from msgs_util.session.losses import RecordedLoss, TopicLosses, record as losses_record
from msgs_util.session.qos_yaml import qos_profiles_yaml
from msgs_util.session.reading import RecordingFileError
from msgs_util.session.recording import SessionWriter
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.resources import share_directories

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000
INFINITE = (9223372036, 854775807)
BEST_EFFORT = {'history': 'keep_last', 'depth': 1, 'reliability': 'best_effort',
               'durability': 'volatile', 'deadline': INFINITE, 'lifespan': INFINITE,
               'liveliness': 'automatic', 'liveliness_lease_duration': INFINITE,
               'avoid_ros_namespace_conventions': False}
RELIABLE = dict(BEST_EFFORT, reliability='reliable', depth=10)
JAZZY = get_typestore(Stores.ROS2_JAZZY)
TYPES = {'/measured_cp': 'geometry_msgs/msg/PoseStamped',
         '/servo_cf': 'geometry_msgs/msg/WrenchStamped',
         '/particles': 'sensor_msgs/msg/PointCloud2'}


class FakeClock:
    """Monotonic seconds that the test advances: chunks close by age deterministically."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def session_messages(n: int = 300) -> list[tuple[str, int, int, object, bytes]]:
    """(topic, log ns, publish ns, message, its CDR bytes): 1 kHz pose and wrench, a cloud every
    50 ms. Serialised once: rclpy leaves the CDR padding bytes uninitialised, so two
    serialisations of one message may differ."""
    rng = np.random.default_rng(5)
    out = []
    for k in range(n):
        stamp = T0 + k * 1_000_000
        out.append(('/measured_cp', stamp + 150_000, stamp, pose_stamped(
            np.array([k * 1e-4, 0.0, 0.1]), np.array([0.0, 0.0, 0.0, 1.0]), stamp, 'device')))
        out.append(('/servo_cf', stamp + 170_000, stamp + 20_000, wrench_stamped(
            np.array([0.0, 0.0, -0.01 * k]), np.zeros(3), stamp, 'device')))
        if k % 50 == 0:
            out.append(('/particles', stamp + 400_000, stamp + 50_000, point_cloud(
                rng.normal(size=(500, 3)), np.arange(500) % 3, stamp, 'scene')))
    return [(topic, log, publish, msg, bytes(serialize_message(msg)))
            for topic, log, publish, msg in out]


def write_session(path: Path, messages, *, chunk_period_s: float = 0.1, scene: bool = True,
                  **kwargs) -> dict[str, int]:
    """Record ``messages`` through SessionWriter; the fake clock runs at message time."""
    clock = FakeClock()
    with SessionWriter(path, chunk_period_s=chunk_period_s, clock=clock, **kwargs) as writer:
        channels = {topic: writer.add_topic(topic, type_name, qos_profiles_yaml(
            [BEST_EFFORT if topic != '/particles' else RELIABLE]), JAZZY.hash_rihs01(type_name))
            for topic, type_name in TYPES.items()}
        writer.add_metadata(SESSION_METADATA, {'session_id': 'test-1', 'model_hash': 'abc'})
        if scene:
            writer.add_attachment('default.yaml', 'application/yaml',
                                  (REPO / 'config/scenes/default.yaml').read_bytes(), log_time=T0)
        for k, (topic, log_time, publish_time, _, data) in enumerate(messages):
            clock.now = (log_time - T0) * 1e-9
            writer.flush_if_due()
            writer.add_message(channels[topic], log_time, publish_time, data, k)
    return channels


@pytest.fixture(scope='module')
def recorded(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp('rec') / 'session.mcap'
    messages = session_messages()
    write_session(path, messages)
    return path, messages


# --- layout ------------------------------------------------------------------------------------

@pytest.mark.parametrize('type_name', ['geometry_msgs/msg/PoseStamped',
                                       'geometry_msgs/msg/WrenchStamped',
                                       'sensor_msgs/msg/PointCloud2', 'sensor_msgs/msg/Joy',
                                       'diagnostic_msgs/msg/DiagnosticArray'])
def test_definition_holds_every_dependency_once_as_jazzy_defines_them(type_name):
    text = message_definition(type_name)
    sections = text.split(f'\n{DEFINITION_SEPARATOR}\n')
    names = [s.split('\n', 1)[0].removeprefix('MSG: ') for s in sections[1:]]
    assert len(names) == len(set(names)) and all('/msg/' not in n for n in names)
    package, _, name = type_name.split('/')
    assert sections[0] == (share_directories()[-1] / package / 'msg' / f'{name}.msg').read_text()
    parsed = get_types_from_msg(text, type_name)
    jazzy = get_typestore(Stores.ROS2_JAZZY)

    def nested(kind, sub) -> str | None:
        if kind == Nodetype.NAME:
            return sub
        return nested(*sub[0]) if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) else None

    def closure(name: str, seen: set[str]) -> set[str]:
        for _, desc in jazzy.fielddefs[name][1]:
            inner = nested(*desc)
            if inner and inner not in seen:
                seen.add(inner)
                closure(inner, seen)
        return seen

    assert set(parsed) == closure(type_name, {type_name})
    assert all(parsed[n] == jazzy.fielddefs[n] for n in parsed)


def test_pose_stamped_definition_appends_header_time_pose_point_quaternion():
    text = message_definition('geometry_msgs/msg/PoseStamped')
    headers = [line for line in text.splitlines() if line.startswith('MSG: ')]
    # depth first, the dependencies of each type in byte-wise order (a std::set in rosbag2)
    assert headers == ['MSG: geometry_msgs/Pose', 'MSG: geometry_msgs/Point',
                       'MSG: geometry_msgs/Quaternion', 'MSG: std_msgs/Header',
                       'MSG: builtin_interfaces/Time']
    assert f'\n{DEFINITION_SEPARATOR}\nMSG: std_msgs/Header\n' in text


def test_check_definition_passes_every_installed_type_and_finds_one_damaged_byte():
    names = sorted(f'{f.parent.parent.name}/msg/{f.stem}'
                   for share in share_directories() for f in share.glob('*/msg/*.msg'))
    assert len(names) > 100
    for name in names:
        check_definition(name, message_definition(name))
    text = message_definition('geometry_msgs/msg/PoseStamped')
    separator = text.index(DEFINITION_SEPARATOR)
    not_a_field = 'neither a field nor a constant'
    for damaged, problem in [
            (text[:separator + 10] + '5' + text[separator + 11:], not_a_field),
            (text.replace('float64 x', 'float64 x\n~float64 w', 1), not_a_field),
            (text.replace('\nPose pose', '\nPise pose', 1), 'uses geometry_msgs/Pise, which it'),
            (text.replace('MSG: geometry_msgs/Point', 'MSG geometry_msgs/Point'), "not 'MSG: "),
    ]:
        with pytest.raises(DefinitionError, match=problem):
            check_definition('geometry_msgs/msg/PoseStamped', damaged)


@pytest.mark.parametrize('name', ['this/msg/Zen', 'antigravity/msg/Fly', 'os/msg/path',
                                  'rclpy/msg/Node', 'geometry_msgs/msg/PoseStampedX',
                                  'std_srvs/srv/Trigger'])
def test_message_class_imports_only_installed_interface_types(name, monkeypatch):
    """A recording names its types: one that is no installed interface package's message (a .msg
    or .idl under msg/; a service is none) is refused before anything is imported (a schema
    this/msg/Zen printed the Zen of Python)."""
    imported = []
    monkeypatch.setattr(importlib, 'import_module', lambda module: imported.append(module))
    with pytest.raises(DefinitionError, match=f'message type {name} is not installed'):
        message_class(name)
    assert imported == []


def test_message_class_gives_installed_types():
    assert message_class('geometry_msgs/msg/PoseStamped') is PoseStamped
    assert message_class('geometry_msgs/PoseStamped') is PoseStamped


def test_qos_yaml_is_byte_for_byte_rosbag2s_and_rosbags_reads_it():
    # as `mcap list channels` shows it for a bag recorded by rosbag2 (metadata version 9)
    rosbag2 = ('- history: keep_last\n  depth: 7\n  reliability: reliable\n  durability: volatile\n'
               '  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n'
               '    sec: 9223372036\n    nsec: 854775807\n  liveliness: automatic\n'
               '  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n'
               '  avoid_ros_namespace_conventions: false')
    assert qos_profiles_yaml([dict(RELIABLE, depth=7)]) == rosbag2
    two = parse_qos(qos_profiles_yaml([BEST_EFFORT, RELIABLE]))
    assert [q.reliability.name for q in two] == ['BEST_EFFORT', 'RELIABLE']
    assert two[0].deadline.sec == INFINITE[0] and two[0].deadline.nsec == INFINITE[1]


def test_rosbags_reads_every_message_with_its_times_and_types(recorded):
    path, messages = recorded
    with AnyReader([path]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES
        assert {c.topic: c.msgcount for c in reader.connections} == {
            t: sum(1 for m in messages if m[0] == t) for t in TYPES}
        assert reader.message_count == len(messages)
        got = [(c.topic, t, raw) for c, t, raw in reader.messages()]
        qos = {c.topic: c.ext.offered_qos_profiles[0].reliability.name for c in reader.connections}
    expected = sorted((topic, log, data) for topic, log, _, _, data in messages)
    assert sorted((topic, t, bytes(raw)) for topic, t, raw in got) == expected
    assert qos == {'/measured_cp': 'BEST_EFFORT', '/servo_cf': 'BEST_EFFORT',
                   '/particles': 'RELIABLE'}


def test_mcap_ros2_decodes_every_message_and_rclpy_deserialises_it(recorded):
    path, messages = recorded
    sent = {(topic, log): (publish, msg) for topic, log, publish, msg, _ in messages}
    count = 0
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            publish, msg = sent[(channel.topic, message.log_time)]
            assert message.publish_time == publish
            assert schema.name == TYPES[channel.topic] and schema.encoding == 'ros2msg'
            assert channel.message_encoding == 'cdr'
            cls = {'/measured_cp': PoseStamped, '/servo_cf': WrenchStamped,
                   '/particles': PointCloud2}[channel.topic]
            assert deserialize_message(message.data, cls) == msg
            if channel.topic == '/measured_cp':
                assert decoded.pose.position.x == msg.pose.position.x
            elif channel.topic == '/particles':
                assert bytes(decoded.data) == bytes(msg.data)
            count += 1
    assert count == len(messages)


def test_summary_has_statistics_indexes_metadata_and_the_scene(recorded):
    path, messages = recorded
    with open(path, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        header = reader.get_header()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    assert header.profile == 'ros2' and header.library.startswith('haptic_anatomy ')
    stats = summary.statistics
    assert stats.message_count == len(messages) and stats.chunk_count == len(summary.chunk_indexes)
    assert stats.message_start_time == messages[0][1]
    assert stats.message_end_time == max(m[1] for m in messages)
    assert len(summary.chunk_indexes) >= 3  # closed by age: 0.1 s of 0.3 s
    assert all(c.compression == 'zstd' and c.message_index_length > 0
               and c.message_index_offsets for c in summary.chunk_indexes)
    assert {ch.metadata['topic_type_hash'] for ch in summary.channels.values()} == {
        JAZZY.hash_rihs01(t) for t in TYPES.values()}
    assert metadata[SESSION_METADATA] == {'session_id': 'test-1', 'model_hash': 'abc'}
    bag = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert bag['version'] == 9 and bag['storage_identifier'] == 'mcap'
    assert bag['message_count'] == len(messages)
    counts = reading.read_summary(path).message_counts()
    assert {t['topic_metadata']['name']: t['message_count']
            for t in bag['topics_with_message_count']} == counts
    assert [(a.name, a.data) for a in attachments] == [
        ('default.yaml', (REPO / 'config/scenes/default.yaml').read_bytes())]


def test_iter_messages_gives_log_time_order(recorded):
    path, messages = recorded
    summary = reading.read_summary(path)
    got = list(reading.iter_messages(summary))
    assert [m.log_time for m in got] == sorted(m[1] for m in messages)
    poses = [m for m in reading.iter_messages(summary, [1])]
    assert len(poses) == 300 and all(m.channel_id == 1 for m in poses)


# --- damage and recovery ------------------------------------------------------------------------

def test_cut_off_file_is_refused_and_recover_keeps_every_complete_chunk(recorded, tmp_path):
    path, messages = recorded
    data = path.read_bytes()
    chunks = sorted(reading.read_summary(path).chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:chunks[2].chunk_start_offset + chunks[2].chunk_length // 2])
    with pytest.raises(RecordingFileError, match='truncated.*recover'):
        reading.read_summary(cut)
    report = recover_mod.recover(cut)
    assert report.output == tmp_path / 'cut.recovered.mcap' and not report.source_complete
    assert report.chunks == 2 and report.lost_chunks == 0
    with AnyReader([report.output]) as reader:
        got = sorted((c.topic, t) for c, t, _ in reader.messages())
        assert reader.message_count == report.messages
    kept_until = chunks[1].message_end_time
    assert got == sorted((m[0], m[1]) for m in messages if m[1] <= kept_until)
    summary = reading.read_summary(report.output)
    assert SESSION_METADATA in summary.metadata and len(summary.attachment_indexes) == 1


def test_corrupt_chunk_in_the_middle_costs_only_that_chunk(recorded, tmp_path):
    path, messages = recorded
    chunks = sorted(reading.read_summary(path).chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    middle = chunks[1]
    spot = middle.chunk_start_offset + middle.chunk_length // 2
    data[spot:spot + 16] = bytes(16)  # overwritten by zeros
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    problems = []
    survivors = list(reading.iter_messages(reading.read_summary(bad), on_problem=problems.append))
    in_middle = [m for m in messages
                 if middle.message_start_time <= m[1] <= middle.message_end_time]
    assert len(problems) == 1 and 'unreadable' in problems[0]
    assert len(survivors) == len(messages) - len(in_middle)
    with pytest.raises(RecordingFileError, match='unreadable'):
        list(reading.iter_messages(reading.read_summary(bad)))
    report = recover_mod.recover(bad, tmp_path / 'fixed.mcap')
    assert report.source_complete and report.lost_chunks == 1
    assert report.lost_messages == len(in_middle) and report.messages == len(survivors)
    with AnyReader([report.output]) as reader:
        assert reader.message_count == len(survivors)


@pytest.mark.parametrize('compression', ['zstd', 'none'])
def test_damaged_chunk_header_is_skipped_to_the_next_chunk(tmp_path, compression):
    path, messages = tmp_path / 'source.mcap', session_messages()
    write_session(path, messages, compression=compression)
    chunks = sorted(reading.read_summary(path).chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    data[chunks[1].chunk_start_offset:chunks[1].chunk_start_offset + 9] = b'\xff' * 9
    bad = tmp_path / 'bad_header.mcap'
    bad.write_bytes(bytes(data))
    report = recover_mod.recover(bad)
    in_second = sum(chunks[1].message_start_time <= m[1] <= chunks[1].message_end_time
                    for m in messages)
    assert report.lost_chunks == 1 and report.messages == len(messages) - in_second


def _cut_before_summary(path: Path, out: Path) -> Path:
    """``path`` as a killed recorder leaves it: cut off after its last chunk and message indexes."""
    last = max(reading.read_summary(path).chunk_indexes, key=lambda c: c.chunk_start_offset)
    out.write_bytes(path.read_bytes()[:last.chunk_start_offset + last.chunk_length
                                      + last.message_index_length])
    return out


def _rosbags_messages(path: Path) -> list[tuple[str, int]]:
    """(topic, log time) of every message of ``path``, each deserialised by rosbags."""
    with AnyReader([path]) as reader:
        return [(c.topic, t) for c, t, raw in reader.messages()
                if reader.deserialize(raw, c.msgtype) is not None]


def _data_section_schema(data: bytes, type_name: str) -> int:
    """Offset of the first schema record of ``type_name`` (the data section's copy)."""
    start = data.find(type_name.encode()) - (1 + 8 + 2 + 4)  # opcode, length, id, name length
    assert data[start] == 0x03
    return start


@pytest.mark.parametrize('with_summary', [True, False])
def test_damaged_record_before_the_first_chunk_costs_nothing(recorded, tmp_path, with_summary):
    # one flipped bit in the length of a schema record (no CRC covers it) made the scan skip
    # to the first chunk, past every channel, metadata record and attachment
    path, messages = recorded
    data = bytearray(path.read_bytes())
    data[_data_section_schema(data, TYPES['/measured_cp']) + 5] ^= 0x10  # length + 2**36
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    if not with_summary:
        bad = _cut_before_summary(bad, tmp_path / 'killed.mcap')
    report = recover_mod.recover(bad)
    assert report.from_summary == with_summary
    assert report.messages == len(messages) and report.lost_chunks == report.lost_messages == 0
    assert sorted(_rosbags_messages(report.output)) == sorted((m[0], m[1]) for m in messages)
    source, recovered = reading.read_summary(path), reading.read_summary(report.output)
    assert {n: m for n, m in recovered.metadata.items() if n != 'rosbag2'} == {
        n: m for n, m in source.metadata.items() if n != 'rosbag2'}
    scene = reading.read_attachment(recovered, recovered.attachment_indexes[0])
    assert scene.data == (REPO / 'config/scenes/default.yaml').read_bytes()
    # the schema: the summary's copy, or else the installed definition of the channel's type
    pose = next(s for s in recovered.schemas.values() if s.name == TYPES['/measured_cp'])
    assert pose.data == message_definition(TYPES['/measured_cp']).encode()
    assert any('schema record at byte' in p for p in report.problems)
    assert with_summary or any('channel /measured_cp: its schema is lost; the definition of '
                               'geometry_msgs/msg/PoseStamped installed here' in p
                               for p in report.problems)


@pytest.mark.parametrize('with_summary', [True, False])
def test_corrupt_schema_text_is_not_copied(recorded, tmp_path, with_summary):
    path, messages = recorded
    data = bytearray(path.read_bytes())
    schema = _data_section_schema(data, TYPES['/measured_cp'])
    separator = data.find(b'\n' + DEFINITION_SEPARATOR.encode() + b'\n', schema)
    data[separator + 10] ^= 0x08  # '=' -> '5': rosbags no longer parses the definition
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    if not with_summary:
        bad = _cut_before_summary(bad, tmp_path / 'killed.mcap')
    report = recover_mod.recover(bad)
    recovered = reading.read_summary(report.output)
    pose = next(s for s in recovered.schemas.values() if s.name == TYPES['/measured_cp'])
    assert pose.data == message_definition(TYPES['/measured_cp']).encode()
    assert len(_rosbags_messages(report.output)) == len(messages)
    replaced = [p for p in report.problems if 'replaced by the definition installed here' in p]
    assert len(replaced) == (0 if with_summary else 1)
    assert with_summary or 'neither a field nor a constant' in replaced[0]


def test_corrupt_qos_of_a_channel_is_reported_and_dropped(recorded, tmp_path):
    path, messages = recorded
    data = bytearray(path.read_bytes())
    channel = data.find(b'/servo_cf')  # its channel record in the data section
    at = data.find(b'\n  reliability: ', channel)
    data[at + 1] = ord('`')  # no longer YAML
    bad = _cut_before_summary(path, tmp_path / 'killed.mcap')
    bad.write_bytes(bytes(data[:len(bad.read_bytes())]))
    report = recover_mod.recover(bad)
    assert report.messages == len(messages)
    assert any(p.startswith('topic /servo_cf: offered_qos_profiles is not YAML (')
               and p.endswith('; written without it') for p in report.problems)
    with AnyReader([report.output]) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        assert reader.message_count == len(messages)
    assert qos['/servo_cf'] == [] and len(qos['/measured_cp']) == 1
    # the writer refuses such a channel before writing anything
    with SessionWriter(tmp_path / 'direct.mcap', fsync=False) as writer:
        with pytest.raises(ValueError, match='topic /x: offered_qos_profiles: profile 1 has no '
                                             'depth'):
            writer.add_channel('/x', 0, {'offered_qos_profiles': '- history: keep_last'})
    assert reading.read_summary(tmp_path / 'direct.mcap').channels == {}


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_damaged_message_index_loses_nothing_and_the_scan_resumes_after_it(tmp_path,
                                                                           compression):
    path = tmp_path / 'indexed.mcap'
    data = bytes(serialize_message(WrenchStamped()))
    with SessionWriter(path, compression=compression, fsync=False) as writer:
        channel = writer.add_topic('/servo_cf', TYPES['/servo_cf'], qos_profiles_yaml([RELIABLE]))
        for chunk in range(5):
            for k in range(100):
                writer.add_message(channel, T0 + chunk * 10**6 + k, T0, data, k)
            writer.flush_chunk()
    second = sorted(reading.read_summary(path).chunk_indexes,
                    key=lambda c: c.chunk_start_offset)[1]
    damaged = bytearray(path.read_bytes())
    at = second.message_index_offsets[channel]
    damaged[at + 1 + 3] ^= 0x10  # its record length runs past the end of the file
    bad = tmp_path / 'bad_index.mcap'
    bad.write_bytes(bytes(damaged))
    report = recover_mod.recover(bad)
    assert report.messages == 500 and report.chunks == 5
    assert report.lost_chunks == report.lost_messages == 0
    assert report.problems == [f'message index record at byte {at} (1615 bytes) is unreadable '
                               f'(record at byte {at} ({2 ** 28 + 1606} bytes) runs past the '
                               'end); no message is lost with it (they are read from their '
                               'chunk)']
    assert len(_rosbags_messages(report.output)) == 500


def test_damaged_attachment_is_refused_by_its_crc(recorded, tmp_path):
    path, _ = recorded
    index = reading.read_summary(path).attachment_indexes[0]
    data = bytearray(path.read_bytes())
    data[index.offset + index.length // 2] ^= 0x01  # inside the scene text
    bad = tmp_path / 'bad_scene.mcap'
    bad.write_bytes(bytes(data))
    summary = reading.read_summary(bad)
    with pytest.raises(RecordingFileError, match="attachment 'default.yaml': attachment CRC "
                                                 'mismatch'):
        reading.read_attachment(summary, summary.attachment_indexes[0])
    report = recover_mod.recover(bad)
    assert any("attachment 'default.yaml': attachment CRC mismatch; not copied" in p
               for p in report.problems)
    assert reading.read_summary(report.output).attachment_indexes == []


def write_poses(path: Path, metadata: dict[str, str] | None = None, **options) -> list:
    """The measured_cp messages of a short session, written by mcap's own Writer with
    ``options``; metadata: a session metadata record first. Returns the messages."""
    messages = [m for m in session_messages(20) if m[0] == '/measured_cp']
    with open(path, 'wb') as f:
        writer = Writer(f, **options)
        writer.start(profile='ros2')
        if metadata is not None:
            writer.add_metadata(SESSION_METADATA, metadata)
        schema = writer.register_schema('geometry_msgs/msg/PoseStamped', 'ros2msg',
                                        message_definition(TYPES['/measured_cp']).encode())
        channel = writer.register_channel('/measured_cp', 'cdr', schema,
                                          {'offered_qos_profiles': qos_profiles_yaml([RELIABLE])})
        for _, log_time, publish_time, _, data in messages:
            writer.add_message(channel, log_time, data, publish_time)
        writer.finish()
    return messages


def test_messages_outside_chunks_are_recovered_into_chunks(tmp_path):
    path = tmp_path / 'unchunked.mcap'
    # as rosbag2's 'fastwrite' preset writes: no chunks
    messages = write_poses(path, use_chunking=False)
    with pytest.raises(RecordingFileError, match='not in indexed chunks.*recover'):
        list(reading.iter_messages(reading.read_summary(path)))
    report = recover_mod.recover(path)
    assert report.messages == len(messages) and report.source_complete
    got = list(reading.iter_messages(reading.read_summary(report.output)))
    assert [(m.log_time, m.publish_time, m.data) for m in got] == [
        (log_time, publish_time, data) for _, log_time, publish_time, _, data in messages]


def test_a_summary_without_schemas_channels_or_metadata_loses_none_of_them(tmp_path):
    # a writer may leave the schemas and channels out of the summary and write no metadata
    # index: they are taken from the data section (they were lost, and every message with them)
    path = tmp_path / 'sparse_summary.mcap'
    messages = write_poses(path, {'session_id': 'sparse', 'session_format': '1'},
                           repeat_channels=False, repeat_schemas=False,
                           index_types=IndexType.ALL & ~IndexType.METADATA)
    report = recover_mod.recover(path)
    assert report.from_summary and report.messages == len(messages), report.problems
    summary = reading.read_summary(report.output)
    assert reading.session_metadata(summary)['session_id'] == 'sparse'
    assert len(list(reading.iter_messages(summary))) == len(messages)


@pytest.mark.parametrize('content, problem', [
    (b'', 'not an MCAP file'),
    (b'name: my_scene\norgans: []\n', 'not an MCAP file'),
    (None, "profile '', not a ROS 2 recording"),
])
def test_foreign_files_are_refused_with_their_name(tmp_path, content, problem):
    path = tmp_path / 'foreign.mcap'
    if content is None:  # a valid MCAP file of another profile
        with open(path, 'wb') as f:
            writer = Writer(f)
            writer.start()
            writer.finish()
    else:
        path.write_bytes(content)
    for call in (reading.read_summary, recover_mod.recover):
        with pytest.raises(InputError, match=problem) as info:
            call(path)
        assert str(path) in str(info.value)
    assert not (tmp_path / 'foreign.recovered.mcap').exists()


def test_file_without_workstation_topics_is_refused(tmp_path):
    path = tmp_path / 'other.mcap'
    with SessionWriter(path) as writer:
        channel = writer.add_topic('/chatter', 'geometry_msgs/msg/PoseStamped',
                                   qos_profiles_yaml([RELIABLE]))
        writer.add_message(channel, T0, T0, serialize_message(PoseStamped()))
    summary = reading.read_summary(path)
    with pytest.raises(RecordingFileError, match="none of the workstation's topics"):
        reading.select_channels(summary)
    with pytest.raises(RecordingFileError, match='no topic /measured_cp'):
        reading.select_channels(summary, ['/measured_cp'])
    assert list(reading.select_channels(summary, ['/chatter'])) == [channel]


def test_recover_refuses_to_overwrite(recorded, tmp_path):
    path, _ = recorded
    existing = tmp_path / 'exists.mcap'
    existing.write_bytes(b'keep me')
    with pytest.raises(RecordingFileError, match='exists'):
        recover_mod.recover(path, existing)
    assert existing.read_bytes() == b'keep me'


# --- a full disk ---------------------------------------------------------------------------------

_FILL = textwrap.dedent('''
    import json, signal, sys
    from msgs_util.session.qos_yaml import qos_profiles_yaml
    from msgs_util.session.recording import RecordingStopped, SessionWriter
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    qos = qos_profiles_yaml([json.loads(sys.argv[2])])
    payload = bytes(range(256)) * 80  # 20 kB, the size of a small cloud
    writer = SessionWriter(sys.argv[1], chunk_max_bytes=100_000, compression='none',
                           clock=lambda: 0.0)
    channel = writer.add_topic('/particles', 'sensor_msgs/msg/PointCloud2', qos)
    k = 0
    try:
        while k < int(sys.argv[3]):
            writer.add_message(channel, 1000 + k, 1000 + k, payload)
            k += 1
        writer.close()
        print(json.dumps({'stopped': False, 'added': k}))
    except RecordingStopped as exc:
        print(json.dumps({'stopped': True, 'added': k, 'kept': exc.messages_kept,
                          'lost': exc.messages_lost, 'closed': exc.closed, 'text': str(exc)}))
''')


def _fill(path: Path, limit: int | None, count: int = 1000) -> dict:
    def limit_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    done = subprocess.run([sys.executable, '-c', _FILL, str(path), json.dumps(BEST_EFFORT),
                           str(count)], cwd=REPO, capture_output=True, text=True, timeout=60,
                          preexec_fn=limit_size if limit else None)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.mark.parametrize('room_after_third_chunk', [50_000, 100])
def test_full_disk_stops_with_a_clear_error_and_leaves_a_valid_file(tmp_path,
                                                                    room_after_third_chunk):
    # the same writes without a limit tell where the third chunk ends
    free = _fill(tmp_path / 'free.mcap', None, count=20)
    assert not free['stopped']
    chunks = sorted(reading.read_summary(tmp_path / 'free.mcap').chunk_indexes,
                    key=lambda c: c.chunk_start_offset)
    third = chunks[2]
    third_end = third.chunk_start_offset + third.chunk_length + third.message_index_length
    path = tmp_path / 'full.mcap'
    result = _fill(path, third_end + room_after_third_chunk)
    assert result['stopped'] and result['closed']
    assert 'file-size limit' in result['text'] and str(path) in result['text']
    # 100 bytes do not hold the summary: the third chunk is given up to make room for it;
    # a chunk holds 5 messages (5 x 20.5 kB records pass chunk_max_bytes)
    kept_chunks = 3 if room_after_third_chunk > 10_000 else 2
    assert result['kept'] == 5 * kept_chunks
    assert result['kept'] + result['lost'] == result['added'] + 1  # + the one that filled it
    assert path.stat().st_size <= third_end + room_after_third_chunk
    with AnyReader([path]) as reader:
        assert reader.message_count == result['kept']
        assert sum(1 for _ in reader.messages()) == result['kept']


@pytest.mark.skipif(shutil.which('strace') is None, reason='strace shows the fsync calls')
@pytest.mark.parametrize('fsync', [True, False])
def test_the_folder_of_a_new_file_is_fsynced_once(tmp_path, fsync):
    # else a power loss may leave no file at all, whatever was fsynced into it
    folder, trace = tmp_path / 'sessions', tmp_path / 'trace'
    folder.mkdir()
    subprocess.run(['strace', '-f', '-e', 'trace=openat,fsync', '-o', str(trace),
                    sys.executable, '-c', 'import sys; from msgs_util.session.recording import '
                    'SessionWriter; SessionWriter(sys.argv[1], fsync=sys.argv[2] == "on").close()',
                    str(folder / 'session.mcap'), 'on' if fsync else 'off'],
                   cwd=REPO, check=True, timeout=60, capture_output=True)
    calls = trace.read_text().splitlines()
    opened = [(k, re.search(r'= (\d+)$', line).group(1)) for k, line in enumerate(calls)
              if f'"{folder}"' in line and 'O_DIRECTORY' in line]
    synced = [(k, re.search(r'fsync\((\d+)', line).group(1)) for k, line in enumerate(calls)
              if 'fsync(' in line]
    if not fsync:
        assert opened == synced == []
        return
    assert len(opened) == 1
    (at, fd), = opened
    assert any(k > at and synced_fd == fd for k, synced_fd in synced)


def test_read_channels_gives_what_iter_messages_gives(recorded, tmp_path):
    path, messages = recorded
    summary = reading.read_summary(path)
    ids = sorted(summary.channels)
    expected = {c: [m for m in reading.iter_messages(summary) if m.channel_id == c] for c in ids}

    def same(got):
        for c in ids:
            assert got[c].data == [m.data for m in expected[c]]
            assert got[c].log_times.tolist() == [m.log_time for m in expected[c]]
            assert got[c].publish_times.tolist() == [m.publish_time for m in expected[c]]
            assert got[c].sequences.tolist() == [m.sequence for m in expected[c]]

    same(reading.read_channels(summary, ids))
    # a damaged message index: that chunk is parsed record by record instead
    data = bytearray(path.read_bytes())
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    at = next(iter(chunk.message_index_offsets.values()))
    data[at + 9] ^= 0xFF  # its channel id
    damaged = tmp_path / 'index.mcap'
    damaged.write_bytes(bytes(data))
    same(reading.read_channels(reading.read_summary(damaged), ids))
    # a corrupt chunk: skipped and reported, as iter_messages does
    data = bytearray(path.read_bytes())
    spot = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[spot:spot + 16] = bytes(16)
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    problems = []
    got = reading.read_channels(reading.read_summary(bad), ids, problems.append)
    survivors = list(reading.iter_messages(reading.read_summary(bad), on_problem=lambda _: None))
    assert len(problems) == 1 and 'unreadable' in problems[0]
    assert sum(len(v.data) for v in got.values()) == len(survivors)
    with pytest.raises(RecordingFileError, match='unreadable'):
        reading.read_channels(reading.read_summary(bad), ids)


# --- losses ------------------------------------------------------------------------------------

def _losses(sequences, publishers: int = 1) -> tuple[TopicLosses, list[int]]:
    """The losses of a topic receiving ``sequences``, and what each message reported."""
    topic = TopicLosses()
    return topic, [topic.add(s, lambda: publishers) for s in sequences]


def test_a_jump_in_the_sequence_numbers_is_counted_as_lost_messages():
    topic, found = _losses([1, 2, 3, 7, 8, 20])
    assert found == [0, 0, 0, 3, 0, 11] and (topic.lost, topic.gaps) == (14, 2)
    assert [(p.first, p.last, p.received) for p in topic.publishers] == [(1, 20, 6)]
    late, _ = _losses([501, 502, 504])  # joined late: what came before is not counted
    assert (late.lost, late.gaps, late.publishers[0].first) == (1, 1, 501)


def test_a_restarted_publisher_starts_anew_and_its_gaps_still_count():
    topic, found = _losses([1, 2, 3, 4, 1, 2, 5, 6])
    assert found == [0, 0, 0, 0, 0, 0, 2, 0] and (topic.lost, topic.gaps) == (2, 1)
    assert [(p.first, p.last, p.lost) for p in topic.publishers] == [(1, 4, 0), (1, 6, 2)]


def test_interleaved_publishers_are_told_apart_by_their_sequence_numbers():
    # two publishers at the same rate, one 1000 ahead; each loses a run of messages
    a = list(range(1, 101))
    b = list(range(1001, 1101))
    sequences = [s for pair in zip(a, b) for s in pair]
    lost_a, lost_b = set(range(30, 40)), set(range(1060, 1065))
    sequences = [s for s in sequences if s not in lost_a | lost_b]
    topic, _ = _losses(sequences, publishers=2)
    assert [(p.first, p.last, p.gaps, p.lost) for p in topic.publishers] == [
        (1, 100, 1, 10), (1001, 1100, 1, 5)]
    # a third publisher that appears (the count says so) is new, not a gap
    topic.add(1200, lambda: 3)
    assert (topic.lost, len(topic.publishers)) == (15, 3)


def test_the_loss_record_is_read_back_and_a_damaged_entry_is_reported(tmp_path):
    topic, _ = _losses([1, 2, 5])
    entries = losses_record({'/measured_cp': topic, '/servo_cf': TopicLosses()})
    path = tmp_path / 'losses.mcap'
    with SessionWriter(path, fsync=False) as writer:     # as the recorder writes them
        channel = writer.add_topic('/servo_cf', TYPES['/servo_cf'], qos_profiles_yaml([RELIABLE]))
        for k, entry in enumerate([{'/measured_cp': '{}'},        # an earlier record
                                   entries | {'/joy': '{"lost": -1, "gaps": 0, '
                                                      '"publishers": []}'}]):
            writer.add_message(channel, T0 + k, T0 + k, bytes(serialize_message(WrenchStamped())))
            writer.flush_chunk()
            writer.add_metadata(LOSSES_METADATA, entry)
    problems = reading.Problems()
    summary = reading.read_summary(path)
    found = reading.recorded_losses(summary, problems)
    assert found == {'/measured_cp': RecordedLoss(2, 1, 1), '/servo_cf': RecordedLoss(0, 0, 0)}
    assert len(problems) == 1 and problems[0].startswith(
        "losses.mcap: the recorder's loss record of /joy does not read")
    # a file cut short (here before the records of its closing) keeps the last record written
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(path.read_bytes()[:summary.metadata_indexes[-1].offset])
    report = recover_mod.recover(cut)
    assert not report.source_complete and report.messages == 2
    assert reading.recorded_losses(reading.read_summary(report.output), problems) == found


def test_a_file_without_a_loss_record_has_none(recorded):
    path, _ = recorded
    assert reading.recorded_losses(reading.read_summary(path), reading.Problems()) is None
