"""numpy <-> ROS messages, checked through rclpy's own serialisation (what goes on the wire)."""
import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import Point, PoseStamped, WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from support import pose_stamped, spin_until, wrench_stamped, wrench_stamped_from_msg
from visualization_msgs.msg import Marker, MarkerArray

from msgs_util.convert import (MarkerArrayEncoder, MessageError, StampedCodec, point_cloud,
                               point_cloud_arrays, point_cloud_fields, pose_from_msg,
                               pose_stamped_arrays, stamp_ns, time_msg, wrench, wrench_array,
                               wrench_from_msg, wrench_stamped_arrays)
from msgs_util.nodes import LATCHED_QOS
from soft_tissue_sim.building.creation import block_model
from soft_tissue_sim.building.model import Material


def _wire(msg):
    """The message as a subscriber receives it."""
    return deserialize_message(serialize_message(msg), type(msg))


def test_stamps_round_trip_in_nanoseconds():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_797_144_518_758_248_143):
        assert stamp_ns(time_msg(ns)) == ns
    assert time_msg(1_500_000_001).sec == 1 and time_msg(1_500_000_001).nanosec == 500_000_001


def test_pose_round_trip():
    p, q = np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.6, 0.0, 0.8])
    msg = _wire(pose_stamped(p, q, 12_345_678_901, 'device'))
    assert isinstance(msg, PoseStamped)
    p2, q2, stamp, frame = pose_from_msg(msg)
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(q2, q)
    assert (stamp, frame) == (12_345_678_901, 'device')


def test_wrench_messages():
    f, t = np.array([1.0, -2.0, 3.5]), np.array([0.01, 0.02, -0.03])
    msg = _wire(wrench_stamped(f, t, 7, 'scene'))
    assert isinstance(msg, WrenchStamped)
    f2, t2, stamp, frame = wrench_stamped_from_msg(msg)
    np.testing.assert_array_equal(f2, f)
    np.testing.assert_array_equal(t2, t)
    assert (stamp, frame) == (7, 'scene')
    f3, t3 = wrench_from_msg(_wire(wrench(f, t)))
    np.testing.assert_array_equal(np.concatenate([f3, t3]), np.concatenate([f, t]))
    array = _wire(wrench_array(f))
    assert list(array.data) == [1.0, -2.0, 3.5] and array.layout.dim[0].size == 3
    array = _wire(wrench_array(f, t))
    np.testing.assert_array_equal(array.data, np.concatenate([f, t]))
    assert array.layout.dim[0].size == 6 and array.layout.dim[0].label == 'wrench'


def test_point_cloud_round_trip_and_layout():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(5000, 3)) * 0.1
    ids = rng.integers(0, 4, size=5000)
    contact = rng.random(5000) < 0.01
    msg = point_cloud(positions, ids, 5_000_000_123, 'scene', contact)
    wire = _wire(msg)
    assert isinstance(wire, PointCloud2)
    assert (wire.height, wire.width, wire.point_step, wire.row_step) == (1, 5000, 16, 80000)
    assert [f.name for f in wire.fields] == ['x', 'y', 'z', 'organ_id', 'contact']
    assert wire.is_dense and stamp_ns(wire.header.stamp) == 5_000_000_123
    p2, ids2, contact2 = point_cloud_arrays(wire)
    np.testing.assert_allclose(p2, positions, atol=1e-7)     # float32 on the wire
    np.testing.assert_array_equal(ids2, ids)
    np.testing.assert_array_equal(contact2, contact)
    # an independent reading of the bytes: little-endian float32 x y z, uint16 id, uint8 contact,
    # one pad byte, 16 bytes a point
    raw = np.frombuffer(bytes(wire.data), dtype=np.dtype(
        [('xyz', '<f4', 3), ('id', '<u2'), ('contact', 'u1'), ('pad', 'u1')]))
    np.testing.assert_array_equal(raw['xyz'], positions.astype(np.float32))
    np.testing.assert_array_equal(raw['id'], ids)
    np.testing.assert_array_equal(raw['contact'], contact)
    assert not raw['pad'].any()
    assert not point_cloud_arrays(point_cloud(positions, ids, 0, 'scene'))[2].any()


def test_point_cloud_with_nan_is_not_dense():
    positions = np.zeros((3, 3))
    positions[1, 2] = np.nan
    assert not point_cloud(positions, np.zeros(3, int), 0, 'scene').is_dense


def test_point_cloud_fields_reads_foreign_layouts():
    msg = point_cloud(np.arange(6.0).reshape(2, 3), np.array([3, 4]), 0, 'scene')
    msg.is_bigendian = True                       # reinterpret: the reader must honour the flag
    raw = np.frombuffer(bytes(msg.data), np.dtype([('xyz', '<f4', 3), ('id', '<u2'), ('c', 'u2')]))
    msg.data = raw.astype([('xyz', '>f4', 3), ('id', '>u2'), ('c', '>u2')]).tobytes()
    fields = point_cloud_fields(msg)
    np.testing.assert_array_equal(fields['x'], [0.0, 3.0])
    np.testing.assert_array_equal(fields['organ_id'], [3, 4])


def _naive_marker_array(positions, triangles, offsets, colors, names, frame, stamp):
    """The same MarkerArray built message by message, as rclpy users usually do."""
    markers = []
    for organ, name in enumerate(names):
        marker = Marker(ns=name, id=organ, type=Marker.TRIANGLE_LIST, action=Marker.ADD)
        marker.header.frame_id = frame
        marker.header.stamp = time_msg(stamp)
        marker.pose.orientation.w = 1.0
        marker.scale.x = marker.scale.y = marker.scale.z = 1.0
        rgba = list(colors[organ]) + [1.0] * (4 - len(colors[organ]))
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = map(float, rgba)
        corners = positions[triangles[offsets[organ]:offsets[organ + 1]].reshape(-1)]
        marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in corners]
        markers.append(marker)
    return MarkerArray(markers=markers)


@pytest.mark.parametrize('names,frame,offsets', [
    (['liver'], 'scene', [0, 40]),
    (['liver', 'gallbladder', 'kidney'], 'scene', [0, 17, 17, 40]),     # an organ with none
    (['a', 'bb', 'ccc', 'dddd', 'eeeee'], 'x', [0, 1, 9, 20, 31, 40]),  # every string alignment
    (['spleen_x', 'gb'], 'frame_with_odd_len', [0, 0, 40]),
])
def test_marker_array_decodes_as_the_message_built_naively(names, frame, offsets):
    rng = np.random.default_rng(len(names))
    positions = rng.normal(size=(60, 3))
    triangles = rng.integers(0, 60, size=(40, 3))
    colors = rng.random((len(names), 4 if len(names) % 2 else 3))
    encoder = MarkerArrayEncoder(triangles, offsets, colors, names, frame)
    for stamp in (0, 1_797_144_518_758_248_143):
        data = encoder.encode(positions, stamp)
        expected = _wire(_naive_marker_array(positions, triangles, offsets, colors.tolist(),
                                             names, frame, stamp))
        # (not byte for byte: the CDR padding bytes are left uninitialised by the serialiser)
        decoded = deserialize_message(data, MarkerArray)
        assert decoded == expected
        assert len(data) == len(serialize_message(expected))
    moved = positions + 0.01
    decoded = deserialize_message(encoder.encode(moved, 5), MarkerArray)
    corners = np.array([[p.x, p.y, p.z] for p in decoded.markers[-1].points])
    np.testing.assert_array_equal(
        corners, moved[triangles[offsets[-2]:offsets[-1]].reshape(-1)].reshape(-1, 3))


def test_marker_array_encoder_refuses_bad_input():
    with pytest.raises(ValueError):
        MarkerArrayEncoder(np.zeros((4, 3), int), [0, 2, 4], np.ones((3, 3)), ['a', 'b'], 'f')
    with pytest.raises(ValueError):
        MarkerArrayEncoder(np.zeros((4, 3), int), [0, 2, 3], np.ones((2, 3)), ['a', 'b'], 'f')
    encoder = MarkerArrayEncoder(np.array([[0, 1, 9]]), [0, 1], np.ones((1, 3)), ['a'], 'f')
    with pytest.raises(ValueError):
        encoder.encode(np.zeros((5, 3)), 0)


def test_marker_array_of_a_model_published_as_bytes_arrives_as_a_message():
    """The encoder on a real model's surfaces, sent over DDS with publish(bytes)."""
    model = block_model((0.04, 0.03, 0.02), 0.01, Material(5000.0, 1060.0, 0.1, 0.0))
    encoder = MarkerArrayEncoder(model.surface_triangles, model.triangle_offsets,
                                 np.array([o.color for o in model.organs]),
                                 [o.name for o in model.organs], model.frame_id)
    moved = model.rest_positions + [0.0, 0.0, 0.001]
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    node = rclpy.create_node('marker_test', context=context)
    received = []
    try:
        executor.add_node(node)
        publisher = node.create_publisher(MarkerArray, 'organ_surfaces', LATCHED_QOS)
        publisher.publish(encoder.encode(moved, 42))
        node.create_subscription(MarkerArray, 'organ_surfaces', received.append, LATCHED_QOS)
        assert spin_until(executor, lambda: received, 10.0)
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
    (marker,) = received[0].markers
    assert (marker.ns, marker.header.frame_id, stamp_ns(marker.header.stamp)) == \
        (model.organs[0].name, 'scene', 42)
    corners = np.array([[p.x, p.y, p.z] for p in marker.points])
    np.testing.assert_array_equal(corners, moved[model.surface_triangles.reshape(-1)])
    np.testing.assert_allclose([marker.color.r, marker.color.g, marker.color.b],
                               model.organs[0].color, atol=1e-6)


# --- stamped messages in bulk --------------------------------------------------------------------

def test_fast_decoders_give_what_rclpy_deserialises():
    rng = np.random.default_rng(3)
    poses, wrenches = [], []
    for k in range(200):
        frame = 'f' * int(rng.integers(0, 13))  # every alignment of the values
        stamp = 1_700_000_000_000_000_000 + int(rng.integers(0, 10 ** 12))
        poses.append(bytes(serialize_message(pose_stamped(rng.normal(size=3), rng.normal(size=4),
                                                          stamp, frame))))
        wrenches.append(bytes(serialize_message(wrench_stamped(rng.normal(size=3),
                                                               rng.normal(size=3), stamp,
                                                               frame))))
    poses.append(poses[0][:-3])  # cut off
    unterminated = bytearray(serialize_message(wrench_stamped(np.ones(3), np.ones(3), 0, 'abc')))
    unterminated[16 + 3] = ord('x')  # the frame id's NUL
    wrenches.append(bytes(unterminated))
    got_poses, got_wrenches = pose_stamped_arrays(poses), wrench_stamped_arrays(wrenches)
    assert got_poses.valid[:-1].all() and not got_poses.valid[-1]
    assert got_wrenches.valid[:-1].all() and not got_wrenches.valid[-1]
    assert got_poses.frame_ids == tuple(sorted({deserialize_message(p, PoseStamped)
                                               .header.frame_id for p in poses[:-1]}))
    for k in range(200):
        pose, wrench = (deserialize_message(poses[k], PoseStamped),
                        deserialize_message(wrenches[k], WrenchStamped))
        p, q = pose.pose.position, pose.pose.orientation
        assert got_poses.stamps[k] == pose.header.stamp.sec * 10 ** 9 + pose.header.stamp.nanosec
        assert got_poses.values[k].tolist() == [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        f, t = wrench.wrench.force, wrench.wrench.torque
        assert got_wrenches.stamps[k] == (wrench.header.stamp.sec * 10 ** 9
                                          + wrench.header.stamp.nanosec)
        assert got_wrenches.values[k].tolist() == [f.x, f.y, f.z, t.x, t.y, t.z]


# --- stamped messages as CDR bytes, one at a time ------------------------------------------------

@pytest.mark.parametrize('msg_type, build', [
    (PoseStamped, lambda v, stamp, frame: pose_stamped(v[:3], v[3:], stamp, frame)),
    (WrenchStamped, lambda v, stamp, frame: wrench_stamped(v[:3], v[3:], stamp, frame))])
def test_stamped_codec_writes_and_reads_what_rclpy_does(msg_type, build):
    rng = np.random.default_rng(5)
    size = 7 if msg_type is PoseStamped else 6
    for frame in ('scene', 'device', 'a', '', 'frame_of_eleven'):
        codec = StampedCodec(msg_type, frame)
        values = rng.normal(size=size)
        stamp = 1_700_000_000_000_000_000 + int(rng.integers(0, 10 ** 12))
        data = codec.encode(stamp, values)
        # byte for byte, but for the alignment padding before the float64 values, which rclpy's
        # serialiser leaves uninitialised (in the codec's template too)
        expected = bytes(serialize_message(build(values, stamp, frame)))
        pad = slice(16 + len(frame) + 1, len(expected) - 8 * size)
        assert len(data) == len(expected)
        assert data[:pad.start] + data[pad.stop:] == expected[:pad.start] + expected[pad.stop:]
        decoded, decoded_stamp, decoded_frame = codec.decode(data)
        assert decoded.tolist() == values.tolist() and decoded_stamp == stamp
        assert decoded_frame == frame
        assert deserialize_message(data, msg_type).header.frame_id == frame
    # another frame id, NaN values: read through rclpy, as they are (the node decides)
    codec = StampedCodec(msg_type, 'scene')
    values = np.full(size, np.nan)
    other = bytes(serialize_message(build(values, 42, 'world')))
    decoded, stamp, frame = codec.decode(other)
    assert frame == 'world' and stamp == 42 and np.isnan(decoded).all()
    # a stamp that is not a time (nanosec >= 1e9) is refused, by either path: it would not
    # encode again
    for frame in ('scene', 'world'):
        bad = build(np.zeros(size), 0, frame)
        bad.header.stamp.sec, bad.header.stamp.nanosec = 2 ** 31 - 1, 10 ** 9
        with pytest.raises(MessageError, match='nanoseconds must be below 1e9'):
            codec.decode(bytes(serialize_message(bad)))


# --- values a message cannot hold ----------------------------------------------------------------

LAST_STAMP = 2 ** 31 * 10 ** 9 - 1      # builtin_interfaces/Time: int32 seconds
FIRST_STAMP = -2 ** 31 * 10 ** 9


def _encoders(stamp):
    """Every encoder of the module with this stamp, each giving what a subscriber reads back:
    the stamps of the message (ns)."""
    codec_pose, codec_wrench = StampedCodec(PoseStamped, 'scene'), StampedCodec(WrenchStamped, 'd')
    marker = MarkerArrayEncoder(np.array([[0, 1, 2]]), [0, 1], np.ones((1, 3)), ['liver'], 'scene')
    return {
        'time_msg': lambda: [stamp_ns(_wire(Marker(header=Header(stamp=time_msg(stamp))))
                                      .header.stamp)],
        'pose_stamped': lambda: [pose_from_msg(_wire(pose_stamped(
            np.zeros(3), np.array([0, 0, 0, 1.0]), stamp, 'scene')))[2]],
        'wrench_stamped': lambda: [wrench_stamped_from_msg(_wire(wrench_stamped(
            np.zeros(3), np.zeros(3), stamp, 'scene')))[2]],
        'point_cloud': lambda: [stamp_ns(_wire(point_cloud(np.zeros((2, 3)), np.zeros(2, int),
                                                           stamp, 'scene')).header.stamp)],
        'StampedCodec(PoseStamped)': lambda: [stamp_ns(deserialize_message(
            codec_pose.encode(stamp, np.zeros(7)), PoseStamped).header.stamp)],
        'StampedCodec(WrenchStamped)': lambda: [stamp_ns(deserialize_message(
            codec_wrench.encode(stamp, np.zeros(6)), WrenchStamped).header.stamp)],
        'MarkerArrayEncoder': lambda: [stamp_ns(m.header.stamp) for m in deserialize_message(
            marker.encode(np.zeros((3, 3)), stamp), MarkerArray).markers],
    }


@pytest.mark.parametrize('name', list(_encoders(0)))
def test_every_encoder_refuses_a_stamp_a_time_cannot_hold(name):
    for stamp in (FIRST_STAMP, -1, LAST_STAMP):     # the limits round-trip through rclpy
        assert _encoders(stamp)[name]() == [stamp], stamp
    for stamp in (LAST_STAMP + 1, 2 ** 32 * 10 ** 9 - 1, FIRST_STAMP - 1, 2 ** 70):
        with pytest.raises(MessageError, match=f'stamp {stamp} ns is outside'):
            _encoders(stamp)[name]()                # it would wrap to another time


def test_point_cloud_refuses_organ_ids_its_field_cannot_hold():
    positions = np.zeros((3, 3))
    ids = point_cloud_arrays(_wire(point_cloud(positions, np.array([0, 7, 65535]), 0, 's')))[1]
    assert ids.tolist() == [0, 7, 65535]
    for bad in ([0, 65536, 1], [-1, 0, 1]):
        with pytest.raises(MessageError, match='uint16 organ_id'):
            point_cloud(positions, np.array(bad), 0, 's')


@pytest.mark.parametrize('offsets', [[0, 0], [0, 0, 0], [0]])  # no organ has a triangle; none
def test_marker_array_of_organs_without_triangles(offsets):
    k = len(offsets) - 1
    names = [f'organ{o}' for o in range(k)]
    encoder = MarkerArrayEncoder(np.zeros((0, 3), int), offsets, np.ones((k, 3)), names, 'scene')
    data = encoder.encode(np.zeros((4, 3)), 42)
    expected = _wire(_naive_marker_array(np.zeros((4, 3)), np.zeros((0, 3), int), offsets,
                                         np.ones((k, 3)).tolist(), names, 'scene', 42))
    assert deserialize_message(data, MarkerArray) == expected
    assert [(m.ns, len(m.points)) for m in expected.markers] == [(n, 0) for n in names]
