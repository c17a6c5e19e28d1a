"""The session file's layout: MCAP and rosbag2 constants, and what the workstation records.

A session is an MCAP file in the layout rosbag2_storage_mcap (ROS 2 Jazzy) writes (profile
``ros2``, ``ros2msg`` schemas, ``cdr`` messages, a ``rosbag2`` metadata record), with the
workstation's own metadata record, node parameters and model attachment; docs/sessions.md
describes it. Times are int ns since the epoch; durations in seconds where named ``_s``.
"""
from __future__ import annotations

import hashlib
import platform

from mcap.data_stream import RecordBuilder
from mcap.records import McapRecord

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
#: Metadata record of the messages the recorder lost (gaps in the publishers' sequence numbers),
#: topic -> JSON (:mod:`.losses`); written when a loss is found and at close, the last one holds.
LOSSES_METADATA = 'haptic_anatomy_losses'
#: Metadata record of a node's parameters: this prefix + the node's name (name -> JSON value).
PARAMETERS_METADATA = 'parameters:'
#: s: a physics step lasts until the next one is received, at most this long; a longer wall-clock
#: gap (a pause or a stall) counts no more contact time, in the simulator's statistics as in grades.
MAX_CONTACT_GAP_S = 0.1
#: Attachment of the simulated model (its .npz file), and its media type.
MODEL_ATTACHMENT, MODEL_MEDIA_TYPE = 'model.npz', 'application/x-npz'
#: What the workstation records by default (relative names resolve in the recorder's namespace):
#: device pose and wrench (CRTK names), tool pose, feedback (per pose and per physics step),
#: simulator events, buttons, diagnostics, particles, the rest state.
WORKSTATION_TOPICS = ('measured_cp', 'servo_cf', 'tool_pose', 'feedback_wrench', 'physics_step',
                      'simulator_events', 'joy', '/diagnostics', 'particles', 'rest_particles',
                      'rest_surfaces')
#: Nodes whose parameters a session records (re-simulation needs them).
WORKSTATION_NODES = ('simulator', 'haptic_bridge')


def record_bytes(record: McapRecord) -> bytes:
    """The bytes of an MCAP record: opcode, length, body."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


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
