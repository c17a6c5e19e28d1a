"""Re-simulation of recorded sessions: the sample session (bags/, recorded from the demo) is
reproduced, bit for bit on the kind of processor that recorded it and within the stated tolerance
on another; altered copies of it (a force changed, a step dropped, a late start, an older format,
another model) are told apart with the right exit status and message."""
from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import deserialize_message, serialize_message

from haptic_anatomy.cli import main as cli
from haptic_anatomy.resimulate import resimulate
from msgs_util.session import reading
from msgs_util.session.layout import LOSSES_METADATA, MODEL_ATTACHMENT, SESSION_METADATA, cpu_name
from msgs_util.session.losses import TopicLosses, record as losses_record
from msgs_util.session.reading import Message
from msgs_util.session.recording import SessionWriter

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / 'bags' / 'sample_session.mcap'
REGENERATE = 'regenerate it with `make sample-session`'


def rewrite(source: Path, target: Path,
            edit: Callable[[str, Message], Message | None] = lambda topic, m: m,
            metadata: Callable[[str, dict], dict | None] = lambda name, data: data,
            attachment: Callable[[str, bytes], bytes | None] = lambda name, data: data,
            rename: Callable[[str], str] = lambda name: name,
            more_metadata: dict[str, dict[str, str]] | None = None) -> Path:
    """Copy a complete session, passing each message (topic, message), each metadata record
    (name, data) and each attachment (name, data) through an edit; a message, metadata record
    or attachment edited to None is dropped; attachments are renamed by ``rename``; ``more_metadata``: records
    added (name -> data)."""
    summary = reading.read_summary(source)
    with SessionWriter(target) as writer:
        channels = {}
        for cid, channel in summary.channels.items():
            schema = summary.schemas[channel.schema_id]
            channels[cid] = writer.add_channel(
                channel.topic, writer.add_schema(schema.name, schema.encoding, schema.data),
                channel.metadata, channel.message_encoding)
        for name, data in summary.metadata.items():
            edited = metadata(name, dict(data)) if name != 'rosbag2' else None
            if edited is not None:
                writer.add_metadata(name, edited)
        for name, data in (more_metadata or {}).items():
            writer.add_metadata(name, data)
        for index in summary.attachment_indexes:
            found = reading.read_attachment(summary, index)
            data = attachment(found.name, found.data)
            if data is not None:
                writer.add_attachment(rename(found.name), found.media_type, data,
                                      log_time=found.log_time)
        for message in reading.iter_messages(summary):
            edited = edit(summary.channels[message.channel_id].topic, message)
            if edited is not None:
                writer.add_message(channels[edited.channel_id], edited.log_time,
                                   edited.publish_time, edited.data, edited.sequence)
    return target


@pytest.fixture(scope='module')
def sample() -> Path:
    assert SAMPLE.is_file(), f'{SAMPLE} is missing: {REGENERATE}'
    return SAMPLE


@pytest.fixture(scope='module')
def sample_result(sample):
    return resimulate(sample)


def test_the_sample_session_is_reproduced(sample, sample_result):
    result = sample_result
    summary = reading.read_summary(sample)
    session = summary.metadata[SESSION_METADATA]
    assert result.session_id == session['session_id'] and result.steps > 500
    assert result.steps == summary.message_counts()['/physics_step']
    assert result.missing_steps == 0
    # the device poses of the first steps can precede the recorder's subscription to them (it
    # subscribes once the device appears): the recorded tool poses stand in for those
    assert result.poses_from_tool_pose < 0.2 * result.steps
    assert result.max_tool_pose_diff == 0.0      # the bridge mapping, replayed, gives its poses
    # the model is the one the session ran, attached to it: no rebuild on this processor
    assert result.model_source == 'attached to the session'
    assert result.reproduced, (f'the sample session is no longer reproduced {result.comparison} '
                               f'(max difference {result.max_force_diff} N): the physics '
                               f'changed; {REGENERATE}')
    assert result.same_processor == (session['cpu'] == cpu_name())
    if result.same_processor:
        assert result.exact and result.max_force_diff == 0.0
    assert result.problems == []


def test_the_sample_session_touches_the_liver(sample):
    """The sample is worth re-simulating: the tool was in contact, so the forces are not zero."""
    summary = reading.read_summary(sample)
    channel = reading.topic_channels(summary, ['physics_step'])['physics_step']
    forces = [np.linalg.norm(np.array([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z]))
              for w in (deserialize_message(m.data, WrenchStamped)
                        for m in reading.iter_messages(summary, [channel.id]))]
    assert sum(f > 0 for f in forces) > 200 and 0.05 < max(forces) < 3.3


def test_the_command_prints_the_comparison_and_exits_0(sample, sample_result, capsys):
    assert cli(['resimulate', str(sample), '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['reproduced'] is True and out['steps'] == sample_result.steps
    assert out['exact'] is sample_result.exact and out['comparison'] == sample_result.comparison
    assert out['realtime_factor'] > 0
    assert out['max_force_diff'] == sample_result.max_force_diff
    assert cli(['resimulate', str(sample)]) == 0
    text = capsys.readouterr().out
    assert '(attached to the session)' in text
    assert ('exact: the recording reproduces its forces bit for bit' if sample_result.exact
            else f'reproduced {sample_result.comparison}') in text


def test_a_session_without_its_model_is_rebuilt_from_its_scene(sample, sample_result, tmp_path):
    """Files recorded before the model was attached: the model is built from the scene, which on
    any processor gives the recorded model (the builder's arithmetic is processor-independent)."""
    bare = rewrite(sample, tmp_path / 'bare.mcap', attachment=lambda name, data: (
        None if name == MODEL_ATTACHMENT else data))
    result = resimulate(bare)
    assert result.model_source == 'built from the scene'
    assert result.reproduced and result.max_force_diff == sample_result.max_force_diff


@pytest.mark.parametrize('name', ['..', '.', '/', '../../escape.yaml', 'a/../../b'])
def test_a_scene_attachment_of_any_name_is_written_under_a_fixed_name(sample, sample_result,
                                                                      tmp_path, name):
    """The attachment's name comes from the file: the scene is written under a fixed name in a
    folder of its own, never where the name points (a name '..' ended in IsADirectoryError)."""
    scene = reading.read_summary(sample).metadata[SESSION_METADATA]['scene_attachment']
    crafted = rewrite(
        sample, tmp_path / 'crafted.mcap',
        metadata=lambda key, data: data if key != SESSION_METADATA else dict(
            data, scene_attachment=name, scene_path=str(tmp_path / 'moved.yaml')),
        attachment=lambda found, data: None if found == MODEL_ATTACHMENT else data,
        rename=lambda found: name if found == scene else found)
    result = resimulate(crafted)
    assert result.model_source == 'built from the scene'
    assert result.reproduced and result.max_force_diff == sample_result.max_force_diff
    assert [p.name for p in tmp_path.iterdir()] == ['crafted.mcap']


@pytest.mark.parametrize('content, problem', [(b'\xff\xfe\x00', 'byte 0 is not UTF-8'),
                                              (b'[' * 100_000, 'its YAML nests too deep')])
def test_a_crafted_scene_attachment_is_refused_in_one_line(sample, tmp_path, capsys, content,
                                                          problem):
    scene = reading.read_summary(sample).metadata[SESSION_METADATA]['scene_attachment']
    crafted = rewrite(
        sample, tmp_path / 'crafted.mcap',
        metadata=lambda key, data: data if key != SESSION_METADATA else dict(
            data, scene_path=str(tmp_path / 'moved.yaml')),
        attachment=lambda found, data: (None if found == MODEL_ATTACHMENT else
                                        content if found == scene else data))
    assert cli(['resimulate', str(crafted)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('haptic-anatomy resimulate: error: ') and err.count('\n') == 1, err
    assert problem in err


def test_a_damaged_model_attachment_is_refused(sample, tmp_path, capsys):
    copy = rewrite(sample, tmp_path / 'damaged.mcap', attachment=lambda name, data: (
        data[:len(data) // 2] if name == MODEL_ATTACHMENT else data))
    assert cli(['resimulate', str(copy)]) == 2
    err = capsys.readouterr().err
    assert f'attachment {MODEL_ATTACHMENT}: not a haptic_anatomy model file' in err
    assert 'Traceback' not in err


def _changed_force(step: int):
    def edit(topic: str, message: Message) -> Message:
        if topic == '/physics_step' and message.sequence == step:
            wrench = deserialize_message(message.data, WrenchStamped)
            wrench.wrench.force.z += 1e-3
            return message._replace(data=serialize_message(wrench))
        return message
    return edit


def test_an_altered_force_is_found(sample, sample_result, tmp_path, capsys):
    altered = rewrite(sample, tmp_path / 'altered.mcap', _changed_force(300))
    result = resimulate(altered)
    assert result.identical_steps <= sample_result.identical_steps
    assert result.max_force_diff == pytest.approx(1e-3, abs=2 * sample_result.max_force_diff)
    assert not result.exact and not result.reproduced
    assert cli(['resimulate', str(altered)]) == 1
    assert 'NOT reproduced' in capsys.readouterr().out


def test_a_step_missing_from_the_recording_is_reported(sample, tmp_path):
    dropped = rewrite(sample, tmp_path / 'gap.mcap',
                      lambda topic, m: None if topic == '/physics_step' and m.sequence == 400
                      else m)
    result = resimulate(dropped)
    assert result.missing_steps == 1 and not result.exact
    assert any('not in the recording' in p for p in result.problems)


def test_messages_the_recorder_lost_are_reported(sample, sample_result, tmp_path, capsys):
    poses = TopicLosses()
    for sequence in (1, 2, 3, 275):
        poses.add(sequence, lambda: 1)
    lossy = rewrite(sample, tmp_path / 'lossy.mcap', more_metadata={LOSSES_METADATA: losses_record(
        {'/measured_cp': poses, '/physics_step': TopicLosses()})})
    result = resimulate(lossy)
    assert result.recorder_lost == {'/measured_cp': 271}
    assert result.problems == ["271 messages of /measured_cp lost by the recorder (gaps in its "
                               "publishers' sequence numbers)"]
    assert result.identical_steps == sample_result.identical_steps   # the record changes no step
    assert cli(['resimulate', str(lossy)]) == (0 if sample_result.reproduced else 1)
    captured = capsys.readouterr()
    assert 'messages lost by the recorder: 271 of /measured_cp' in captured.out
    assert 'resimulate: 271 messages of /measured_cp lost by the recorder' in captured.err
    # the sample lost nothing; a file of a recorder before the record says it was not recorded
    assert sample_result.recorder_lost == {}
    cli(['resimulate', str(sample)])
    assert 'messages lost by the recorder: none' in capsys.readouterr().out
    older = rewrite(sample, tmp_path / 'older.mcap',
                    metadata=lambda name, data: None if name == LOSSES_METADATA else data)
    assert resimulate(older).recorder_lost is None
    cli(['resimulate', str(older)])
    assert 'messages lost by the recorder: not recorded' in capsys.readouterr().out


def test_a_recording_that_starts_after_the_physics_is_refused(sample, tmp_path, capsys):
    late = rewrite(sample, tmp_path / 'late.mcap',
                   lambda topic, m: None if topic == '/physics_step' and m.sequence < 10 else m)
    assert cli(['resimulate', str(late)]) == 2
    assert 'starts at physics step 10' in capsys.readouterr().err


def test_an_older_session_format_is_refused(sample, tmp_path, capsys):
    def older(name: str, data: dict) -> dict:
        if name == SESSION_METADATA:
            del data['session_format']
        return data
    old = rewrite(sample, tmp_path / 'old.mcap', metadata=older)
    assert cli(['resimulate', str(old)]) == 2
    err = capsys.readouterr().err
    assert 'session format absent' in err and 'Traceback' not in err


def test_another_model_is_refused(sample, tmp_path, capsys):
    def other_model(name: str, data: dict) -> dict:
        if name == SESSION_METADATA:
            data['model_hash'] = '0' * 64
        elif name.endswith('/simulator'):
            data['model_hash'] = json.dumps('0' * 64)
        return data
    changed = rewrite(sample, tmp_path / 'model.mcap', metadata=other_model)
    assert cli(['resimulate', str(changed)]) == 2
    assert ('recorded with model 000000000000 (software 0.1.0); the model attached to the '
            'session is ') in capsys.readouterr().err
    # the recorder's model is not the simulator's
    mixed = rewrite(sample, tmp_path / 'mixed.mcap', metadata=lambda name, data: (
        dict(data, model_hash='0' * 64) if name == SESSION_METADATA else data))
    assert cli(['resimulate', str(mixed)]) == 2
    assert 'the session names model 000000000000, its simulator model ' in \
        capsys.readouterr().err


def test_missing_parameters_and_topics_are_named(sample, tmp_path, capsys):
    no_bridge = rewrite(sample, tmp_path / 'nobridge.mcap',
                        metadata=lambda name, data: {} if name.endswith('haptic_bridge')
                        else data)
    assert cli(['resimulate', str(no_bridge)]) == 2
    assert 'lack' in capsys.readouterr().err
    no_steps = rewrite(sample, tmp_path / 'nosteps.mcap',
                       lambda topic, m: None if topic == '/physics_step' else m)
    assert cli(['resimulate', str(no_steps)]) == 2
    assert 'no physics step is recorded' in capsys.readouterr().err


@pytest.mark.parametrize('name, value', [
    ('pose_timeout', 'abc'), ('pose_timeout', float('nan')), ('pose_timeout', 1e300),
    ('pose_timeout', -1.0), ('device_frame', 5), ('scene_frame', None), ('clutch_button', 'x'),
    ('clutch_button', True)])
def test_crafted_bridge_parameters_are_refused_in_one_line(sample, tmp_path, capsys, name, value):
    copy = rewrite(sample, tmp_path / 'crafted.mcap', metadata=lambda key, data: (
        dict(data, **{name: json.dumps(value)}) if key == 'parameters:/haptic_bridge' else data))
    assert cli(['resimulate', str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('haptic-anatomy resimulate: error: ') and err.count('\n') == 1, err
    assert f'the recorded parameters are not valid: {name} ' in err


def test_a_truncated_or_foreign_file_is_refused_without_a_traceback(sample, tmp_path):
    truncated = tmp_path / 'cut.mcap'
    truncated.write_bytes(sample.read_bytes()[:sample.stat().st_size // 2])
    foreign = tmp_path / 'notes.mcap'
    foreign.write_text('not a recording\n')
    for path, text in ((truncated, 'haptic-anatomy recover'), (foreign, 'not an MCAP file'),
                       (tmp_path / 'absent.mcap', 'absent.mcap')):
        run = subprocess.run([sys.executable, '-m', 'haptic_anatomy.cli', 'resimulate',
                              str(path)], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert run.returncode == 2 and text in run.stderr and 'Traceback' not in run.stderr, \
            run.stderr


def test_a_simulator_restart_and_undecodable_messages_are_told(sample, tmp_path, capsys):
    restarted = rewrite(sample, tmp_path / 'restart.mcap',
                        lambda topic, m: m._replace(sequence=m.sequence - 600)
                        if topic == '/physics_step' and m.sequence > 600 else m)
    assert cli(['resimulate', str(restarted)]) == 2
    assert 'the simulator restarted' in capsys.readouterr().err
    seen = Counter()

    def garble(topic, m):       # the 500th physics step and device pose
        seen[topic] += 1
        return (m._replace(data=b'\x00\x01\x00\x00garbage')
                if topic in ('/physics_step', '/measured_cp') and seen[topic] == 500 else m)

    garbled = rewrite(sample, tmp_path / 'garbled.mcap', garble)
    result = resimulate(garbled)
    assert not result.exact and result.missing_steps == 1
    assert any('1 physics_step messages do not decode' in p for p in result.problems)
    assert any('1 measured_cp messages do not decode' in p for p in result.problems)
    no_radius = rewrite(sample, tmp_path / 'noradius.mcap',
                        metadata=lambda name, data: {k: v for k, v in data.items()
                                                     if k != 'tool_radius'})
    assert cli(['resimulate', str(no_radius)]) == 2
    assert 'lack tool_radius' in capsys.readouterr().err
