"""numpy <-> ROS 2 messages of the workstation: poses, wrenches, particle clouds, organ surfaces.

Every function takes and returns numpy arrays in SI units (metres, newtons, newton-metres);
quaternions are (x, y, z, w); stamps are integer nanoseconds (``builtin_interfaces/Time`` inside
messages, whose int32 seconds hold -2**31 s to 2**31 s - 1 ns: every encoder refuses a stamp
outside with :class:`MessageError`, as it refuses any value its field cannot hold); frames are
named by the caller.

The haptic-rate stamped messages (:class:`StampedCodec`) and the organ surfaces
(:class:`MarkerArrayEncoder`) are written as CDR bytes with numpy and :mod:`struct`, which
``Publisher.publish(bytes)`` sends as they are and every ROS 2 reader (rclpy, RViz2, Foxglove,
rosbag2) decodes as the message; building message objects costs far more (measured figures in
docs/sessions.md).
"""
from __future__ import annotations

import struct
from typing import NamedTuple, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PoseStamped, Wrench, WrenchStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from soft_tissue_sim.errors import InputError

NS_PER_S = 1_000_000_000


#: int32 seconds of builtin_interfaces/Time: the stamps it holds are [-2**31 s, 2**31 s - 1 ns]
_SEC_RANGE = (-2 ** 31, 2 ** 31 - 1)


class MessageError(InputError):
    """Serialised bytes that are not a message of the expected type, or values that a message
    field cannot hold."""


def _time_parts(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of builtin_interfaces/Time for ``stamp_ns`` (int, ns since the clock's
    epoch); MessageError for a stamp that its int32 seconds cannot hold (before -2**31 s or from
    2**31 s on: it would wrap)."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    if not _SEC_RANGE[0] <= sec <= _SEC_RANGE[1]:
        raise MessageError(f'stamp {int(stamp_ns)} ns is outside what a builtin_interfaces/Time '
                           f'holds (int32 seconds: from {_SEC_RANGE[0]} s to just under '
                           f'{_SEC_RANGE[1] + 1} s)')
    return sec, nanosec


def time_msg(stamp_ns: int) -> Time:
    """builtin_interfaces/Time of ``stamp_ns`` (int, nanoseconds since the clock's epoch)."""
    sec, nanosec = _time_parts(stamp_ns)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(stamp: Time) -> int:
    """Nanoseconds (int) of a builtin_interfaces/Time."""
    return stamp.sec * NS_PER_S + stamp.nanosec


# --- poses ---------------------------------------------------------------------------------------

def pose_from_msg(msg: PoseStamped) -> tuple[np.ndarray, np.ndarray, int, str]:
    """(position (3,) m, quaternion (4,) x y z w, stamp ns, frame id) of a PoseStamped."""
    p, q = msg.pose.position, msg.pose.orientation
    return (np.array((p.x, p.y, p.z)), np.array((q.x, q.y, q.z, q.w)),
            stamp_ns(msg.header.stamp), msg.header.frame_id)


# --- wrenches ------------------------------------------------------------------------------------

def wrench(force: np.ndarray, torque: np.ndarray) -> Wrench:
    """geometry_msgs/Wrench of force (3,) N and torque (3,) N m."""
    msg = Wrench()
    f, t = msg.force, msg.torque
    f.x, f.y, f.z = (float(v) for v in force)
    t.x, t.y, t.z = (float(v) for v in torque)
    return msg


def wrench_from_msg(msg: Wrench) -> tuple[np.ndarray, np.ndarray]:
    """(force (3,) N, torque (3,) N m) of a geometry_msgs/Wrench."""
    f, t = msg.force, msg.torque
    return np.array((f.x, f.y, f.z)), np.array((t.x, t.y, t.z))


def wrench_array(force: np.ndarray, torque: np.ndarray | None = None) -> Float64MultiArray:
    """Float64MultiArray [fx fy fz] (N), or [fx fy fz tx ty tz] (N, N m) when torque is given.

    The layout for effort-command controllers of ros2_control (e.g. Force Dimension devices):
    one dimension labelled ``wrench`` of size 3 or 6.
    """
    values = [float(v) for v in force]
    if torque is not None:
        values += [float(v) for v in torque]
    msg = Float64MultiArray(data=values)
    msg.layout.dim = [MultiArrayDimension(label='wrench', size=len(values), stride=len(values))]
    return msg


# --- stamped messages as CDR bytes, one at a time ------------------------------------------------

#: float64 payload of each stamped type, in order: PoseStamped x y z (m) qx qy qz qw; WrenchStamped
#: force x y z (N), torque x y z (N m).
_PAYLOAD = {PoseStamped: lambda m: np.concatenate(pose_from_msg(m)[:2]),
            WrenchStamped: lambda m: np.concatenate(wrench_from_msg(m.wrench))}
_HEADER_STAMP = struct.Struct('<iI')    # after the 4-byte encapsulation


class StampedCodec:
    """CDR bytes <-> values of one stamped type (PoseStamped, WrenchStamped) in one frame, for the
    topics at haptic rate.

    Building a message object and letting rclpy serialise it costs about 40 us of Python; this
    fills in a serialised template instead (the stamp and the float64 payload; the frame id is
    fixed at construction), a few microseconds. :meth:`decode` reads a message of that frame id
    in little-endian CDR by offsets, and lets rclpy deserialise any other (another frame id or
    byte order), so every valid message reads the same. Publish the bytes with
    ``publisher.publish(data)``; take them with ``create_subscription(..., raw=True)``.

    values : PoseStamped (7,) x y z (m) qx qy qz qw; WrenchStamped (6,) force (N), torque (N m)
    """

    def __init__(self, msg_type: type, frame_id: str) -> None:
        self.msg_type = msg_type
        self.frame_id = frame_id
        message = msg_type()
        message.header.frame_id = frame_id
        self._payload = _PAYLOAD[msg_type]
        self._template = bytes(serialize_message(message))
        self._values = struct.Struct(f'<{len(self._payload(message))}d')
        self._at = len(self._template) - self._values.size
        self._frame_end = 16 + len(frame_id.encode()) + 1    # length, bytes, NUL

    def encode(self, stamp: int, values: Sequence[float]) -> bytes:
        """CDR of the message; stamp : int ns; values : the payload (docstring of the class)."""
        data = bytearray(self._template)
        _HEADER_STAMP.pack_into(data, 4, *_time_parts(stamp))
        self._values.pack_into(data, self._at, *values)
        return bytes(data)

    def decode(self, data: bytes) -> tuple[np.ndarray, int, str]:
        """(payload (k,) float64, stamp ns, frame id) of a serialised message; MessageError
        for bytes that are not one, or whose stamp is not a time (nanosec of 1e9 or more: the
        stamp would not encode again)."""
        template = self._template
        if (len(data) == len(template) and data[:4] == template[:4]
                and data[12:self._frame_end] == template[12:self._frame_end]):
            sec, nanosec = _HEADER_STAMP.unpack_from(data, 4)
            values, frame_id = np.array(self._values.unpack_from(data, self._at)), self.frame_id
        else:
            try:
                message = deserialize_message(data, self.msg_type)
            except RuntimeError as exc:     # rclpy's RMWError
                raise MessageError(f'{len(data)} bytes that are not a '
                                   f'{self.msg_type.__name__}: {exc}') from None
            sec, nanosec = message.header.stamp.sec, message.header.stamp.nanosec
            values, frame_id = self._payload(message), message.header.frame_id
        if nanosec >= NS_PER_S:
            raise MessageError(f'a {self.msg_type.__name__} stamped {sec} s {nanosec} ns (the '
                               'nanoseconds must be below 1e9)')
        return values, sec * NS_PER_S + nanosec, frame_id


# --- stamped messages in bulk --------------------------------------------------------------------

class StampedArrays(NamedTuple):
    """Messages of a stamped type decoded together.

    stamps : (n,) int64, header stamps, ns
    values : (n, k) float64, the message's k float64 fields in order (SI units)
    valid : (n,) bool, False for bytes that are not a well-formed CDR message of the type
        (their stamp and values are 0)
    frame_ids : distinct header frame ids of the valid messages, sorted
    """
    stamps: np.ndarray
    values: np.ndarray
    valid: np.ndarray
    frame_ids: tuple[str, ...]


def _decode_stamped(datas: Sequence[bytes], k: int) -> StampedArrays:
    """CDR (XCDR1, either byte order) of ``std_msgs/Header`` followed by k float64, with numpy.

    Layout after the 4-byte encapsulation header (alignment counts from its end): int32 sec,
    uint32 nanosec, uint32 frame id length L (with its NUL), L bytes, padding to 8, k float64.
    Messages are grouped by byte length; within a group the string length is read per message
    and the message is valid if its length is exactly the one the layout gives.
    """
    n = len(datas)
    stamps, values = np.zeros(n, np.int64), np.zeros((n, k))
    valid = np.zeros(n, bool)
    frames: set[bytes] = set()
    lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)
    for length in np.unique(lengths).tolist():
        if length < 4 + 12 + 1 + 8 * k:
            continue
        members = np.flatnonzero(lengths == length)
        rows = np.frombuffer(b''.join([datas[i] for i in members.tolist()]),
                             np.uint8).reshape(len(members), length)
        for flag, order in ((1, '<'), (0, '>')):  # encapsulation 00 01: CDR_LE, 00 00: CDR_BE
            sel = np.flatnonzero((rows[:, 0] == 0) & (rows[:, 1] == flag))
            if not len(sel):
                continue
            part = rows[sel]
            strlen = part[:, 12:16].copy().view(order + 'u4').ravel().astype(np.int64)
            good = (strlen >= 1) & (4 + (12 + strlen + 7) // 8 * 8 + 8 * k == length)
            good[good] = part[good, 16 + strlen[good] - 1] == 0  # the string's NUL
            # a stamp that is no time, as StampedCodec.decode refuses it
            nsec = part[:, 8:12].copy().view(order + 'u4').ravel()
            good &= nsec < NS_PER_S
            part, strlen, rows_at = part[good], strlen[good], members[sel[good]]
            if not len(part):
                continue
            sec = part[:, 4:8].copy().view(order + 'i4').ravel().astype(np.int64)
            nanosec = nsec[good].astype(np.int64)
            stamps[rows_at] = sec * NS_PER_S + nanosec
            values[rows_at] = part[:, length - 8 * k:].copy().view(order + 'f8')
            valid[rows_at] = True
            for size in np.unique(strlen).tolist():
                names = part[strlen == size, 16:16 + size - 1]
                first = names[0]
                frames.add(first.tobytes())
                others = names[(names != first).any(axis=1)]
                if len(others):
                    frames.update(r.tobytes() for r in np.unique(others, axis=0))
    return StampedArrays(stamps, values, valid,
                         tuple(sorted(f.decode('utf-8', 'replace') for f in frames)))


def pose_stamped_arrays(datas: Sequence[bytes]) -> StampedArrays:
    """CDR bytes of n ``geometry_msgs/PoseStamped``: values (n, 7) = x y z (m), qx qy qz qw."""
    return _decode_stamped(datas, 7)


def wrench_stamped_arrays(datas: Sequence[bytes]) -> StampedArrays:
    """CDR bytes of n ``geometry_msgs/WrenchStamped``: values (n, 6) = force (N), torque (N m)."""
    return _decode_stamped(datas, 6)


# --- particle clouds -----------------------------------------------------------------------------

#: PointCloud2 layout of the particle cloud: float32 x y z (m), uint16 organ_id, uint8 contact
#: (1: the tool holds the particle), one pad byte; 16 bytes a point.
CLOUD_FIELDS = (
    PointField(name='x', offset=0, datatype=PointField.FLOAT32, count=1),
    PointField(name='y', offset=4, datatype=PointField.FLOAT32, count=1),
    PointField(name='z', offset=8, datatype=PointField.FLOAT32, count=1),
    PointField(name='organ_id', offset=12, datatype=PointField.UINT16, count=1),
    PointField(name='contact', offset=14, datatype=PointField.UINT8, count=1),
)
_CLOUD_DTYPE = np.dtype({'names': ['xyz', 'organ_id', 'contact'],
                         'formats': [('<f4', 3), '<u2', 'u1'], 'offsets': [0, 12, 14],
                         'itemsize': 16})
_FIELD_DTYPES = {PointField.INT8: 'i1', PointField.UINT8: 'u1', PointField.INT16: 'i2',
                 PointField.UINT16: 'u2', PointField.INT32: 'i4', PointField.UINT32: 'u4',
                 PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}


def point_cloud(positions: np.ndarray, organ_ids: np.ndarray, stamp: int, frame_id: str,
                contact: np.ndarray | None = None) -> PointCloud2:
    """PointCloud2 (one row, :data:`CLOUD_FIELDS`) of the particles.

    positions : (n, 3) float, m, in ``frame_id`` (sent as float32)
    organ_ids : (n,) int in [0, 65535], organ index of each particle (MessageError outside:
        the uint16 field cannot hold it)
    stamp : int, ns
    contact : (n,) bool, particles the tool holds (None: none)
    """
    positions, organ_ids = np.asarray(positions), np.asarray(organ_ids)
    if organ_ids.size and not 0 <= organ_ids.min() <= organ_ids.max() <= 65535:
        raise MessageError(f'organ ids {organ_ids.min()}..{organ_ids.max()} do not fit the '
                           'uint16 organ_id field of the cloud (0..65535)')
    n = len(positions)
    buffer = np.zeros(n, dtype=_CLOUD_DTYPE)
    buffer['xyz'] = positions
    buffer['organ_id'] = organ_ids
    if contact is not None:
        buffer['contact'] = contact
    msg = PointCloud2(height=1, width=n, fields=list(CLOUD_FIELDS), is_bigendian=False,
                      point_step=_CLOUD_DTYPE.itemsize, row_step=_CLOUD_DTYPE.itemsize * n,
                      is_dense=bool(np.isfinite(positions.sum())))  # a sum is finite iff all are
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.data = buffer.tobytes()  # bytes, not a memoryview: ~1000x faster (docs/sessions.md)
    return msg


def point_cloud_fields(msg: PointCloud2) -> np.ndarray:
    """Structured (height * width,) array of any PointCloud2, one numpy field per PointField.

    Reads the message's own field table (names, offsets, types, byte order), so it reads clouds of
    other publishers as well as those of :func:`point_cloud`.
    """
    order = '>' if msg.is_bigendian else '<'
    dtype = np.dtype({'names': [f.name for f in msg.fields],
                      'formats': [(order + _FIELD_DTYPES[f.datatype], (f.count,))
                                  if f.count > 1 else order + _FIELD_DTYPES[f.datatype]
                                  for f in msg.fields],
                      'offsets': [f.offset for f in msg.fields], 'itemsize': msg.point_step})
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.row_step)
    return rows[:, :msg.width * msg.point_step].copy().view(dtype).reshape(-1)


def point_cloud_arrays(msg: PointCloud2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (n, 3) float64 m, organ_ids (n,) int64, contact (n,) bool) of a particle
    cloud of :func:`point_cloud` (contact all False if the cloud has no ``contact`` field)."""
    fields = point_cloud_fields(msg)
    positions = np.stack([fields['x'], fields['y'], fields['z']], axis=1).astype(np.float64)
    contact = (fields['contact'] != 0 if 'contact' in fields.dtype.names
               else np.zeros(len(fields), bool))
    return positions, fields['organ_id'].astype(np.int64), contact


# --- organ surfaces ------------------------------------------------------------------------------

class MarkerArrayEncoder:
    """The deformed organ surfaces as a ``visualization_msgs/MarkerArray``, serialised with numpy.

    One TRIANGLE_LIST marker per organ (namespace = organ name, id = organ index, its colour,
    scale 1, identity pose); its points are the organ's surface triangle corners, three per
    triangle. The topology is fixed at construction; :meth:`encode` fills in the positions.

    The bytes are the CDR of the message (what rclpy would serialise): rclpy serialises a template
    message once, and :meth:`encode` replaces each marker's stamp, point count and points in it.
    Every point is 24 bytes, a multiple of the 8-byte CDR alignment, so no field after a point list
    moves out of alignment when the number of points changes.
    """

    _SENTINEL_SEC = 0x5A5A5A5A
    _SENTINEL_NSEC = 0x35A5A5A5

    def __init__(self, triangles: np.ndarray, triangle_offsets: np.ndarray,
                 colors: np.ndarray, names: Sequence[str], frame_id: str) -> None:
        """
        triangles : (t, 3) int, particle indices (into the positions given to :meth:`encode`)
        triangle_offsets : (k + 1,) int, organ o owns triangles[offsets[o]:offsets[o + 1]]
        colors : (k, 3) or (k, 4) float in [0, 1], RGB(A) per organ (alpha 1 if absent)
        names : k organ names (marker namespaces)
        frame_id : frame of the positions
        """
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        offsets = np.asarray(triangle_offsets, dtype=np.int64)
        colors = np.asarray(colors, dtype=np.float64)
        k = len(offsets) - 1
        if len(names) != k or colors.shape[0] != k or colors.shape[1] not in (3, 4):
            raise ValueError(f'{k} organs need {k} names and a ({k}, 3|4) colour array, got '
                             f'{len(names)} names and colours of shape {colors.shape}')
        if k and (offsets[0] != 0 or offsets[-1] != len(triangles) or np.any(np.diff(offsets) < 0)):
            raise ValueError(f'triangle_offsets {offsets.tolist()} do not split '
                             f'{len(triangles)} triangles')
        self._index = triangles.reshape(-1)                   # (3 t,) corners, organ by organ
        self._max_index = int(self._index.max()) if len(self._index) else -1
        self._bounds = (3 * 24 * offsets).tolist()            # byte offsets of each organ's points
        self._counts = [struct.pack('<I', 3 * int(c)) for c in np.diff(offsets)]
        one, two = (serialize_message(self._template(colors, names, frame_id, points))
                    for points in (1, 2))
        self._segments = self._split(one, two, k)

    def _template(self, colors: np.ndarray, names: Sequence[str], frame_id: str,
                  points: int) -> MarkerArray:
        markers = []
        for organ, (name, color) in enumerate(zip(names, colors)):
            marker = Marker(ns=str(name), id=organ, type=Marker.TRIANGLE_LIST,
                            action=Marker.ADD)
            marker.header.frame_id = frame_id
            marker.header.stamp = Time(sec=self._SENTINEL_SEC, nanosec=self._SENTINEL_NSEC)
            marker.pose.orientation.w = 1.0
            marker.scale.x = marker.scale.y = marker.scale.z = 1.0
            rgba = [float(c) for c in color] + [1.0] * (4 - len(color))
            marker.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
            marker.points = [self._sentinel_point(organ)] * points
            markers.append(marker)
        return MarkerArray(markers=markers)

    @staticmethod
    def _sentinel_point(organ: int) -> Point:
        return Point(x=1.0e-300 * (organ + 1), y=-2.0e-300, z=3.0e-300)

    def _split(self, one: bytes, two: bytes, k: int) -> list[bytes]:
        """Constant template bytes between the holes (stamp, point count, points) of each marker."""
        stamp = _HEADER_STAMP.pack(self._SENTINEL_SEC, self._SENTINEL_NSEC)
        segments, start = [], 0
        for organ in range(k):
            p = self._sentinel_point(organ)
            point = struct.pack('<3d', p.x, p.y, p.z)
            at_stamp = one.index(stamp, start)
            at_points = one.index(point, at_stamp + len(stamp))
            # The count precedes the points directly or across 4 bytes of alignment padding; the
            # 2-point template (shifted by 24 bytes per earlier marker) tells which.
            shift = 24 * organ
            at_count = next(c for c in (at_points - 4, at_points - 8)
                            if one[c:c + 4] == struct.pack('<I', 1)
                            and two[c + shift:c + shift + 4] == struct.pack('<I', 2))
            segments += [one[start:at_stamp], one[at_stamp + 8:at_count],
                         one[at_count + 4:at_points]]
            start = at_points + 24
        segments.append(one[start:])
        return segments

    def encode(self, positions: np.ndarray, stamp: int) -> bytes:
        """CDR bytes of the MarkerArray at these particle positions.

        positions : (n, 3) float, m, in the encoder's frame; n > every triangle index
        stamp : int, ns (every marker's header stamp)
        Publish with ``publisher.publish(data)`` on a MarkerArray publisher; decode with
        ``rclpy.serialization.deserialize_message(data, MarkerArray)``.
        """
        positions = np.asarray(positions)
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) <= self._max_index:
            raise ValueError(f'positions must be (n > {self._max_index}, 3), got {positions.shape}')
        corners = np.ascontiguousarray(positions[self._index], dtype='<f8')
        data = memoryview(corners.view(np.uint8).reshape(-1))   # bytes, no copy; may be empty
        stamp_bytes = _HEADER_STAMP.pack(*_time_parts(stamp))
        seg, bounds = self._segments, self._bounds
        parts = []
        for organ, count in enumerate(self._counts):
            parts += [seg[3 * organ], stamp_bytes, seg[3 * organ + 1], count,
                      seg[3 * organ + 2], data[bounds[organ]:bounds[organ + 1]]]
        parts.append(seg[-1])
        return b''.join(parts)
