"""Cost of the messages of msgs_util.convert; prints one JSON object.

A 5000-particle cloud, a 5000-point surface marker (1667 triangles; the default scene's surfaces
are of that order) and the haptic-rate PoseStamped, median of repeated builds, in microseconds:

- ``cloud_build_us``: :func:`point_cloud` (PointCloud2 message, data assigned as bytes)
- ``cloud_serialize_us``: rclpy serialising that message (what publish costs on top)
- ``marker_encode_us``: :class:`MarkerArrayEncoder` (CDR bytes, nothing left to serialise)
- ``marker_naive_build_us`` + ``marker_serialize_us``: the usual way, a Point object per point
- ``marker_cached_update_us``: Point objects built once, their fields updated each time
- ``pose_encode_us``, ``pose_decode_us``: :class:`StampedCodec` (CDR bytes of a PoseStamped)
- ``pose_message_serialize_us``, ``pose_deserialize_us``: the usual way, a message object built
  and serialised by rclpy, and rclpy deserialising
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geometry_msgs.msg import Point, PoseStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from msgs_util.convert import MarkerArrayEncoder, StampedCodec, point_cloud, time_msg  # noqa: E402

POINTS = 5000


def median_us(function, repeats: int = 50) -> float:
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return round(statistics.median(times) * 1e6, 1)


def main() -> None:
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(POINTS, 3)) * 0.05
    organ_ids = rng.integers(0, 4, size=POINTS)
    triangles = rng.integers(0, POINTS, size=(POINTS // 3, 3))
    corners = positions[triangles.reshape(-1)]

    cloud = point_cloud(positions, organ_ids, 0, 'scene')
    encoder = MarkerArrayEncoder(triangles, [0, len(triangles)], [[0.8, 0.3, 0.3]], ['liver'],
                                 'scene')

    def naive():
        marker = Marker(type=Marker.TRIANGLE_LIST)
        marker.points = [Point(x=x, y=y, z=z) for x, y, z in corners.tolist()]
        return MarkerArray(markers=[marker])

    cached = [Point() for _ in range(len(corners))]

    def cached_update():
        for point, (x, y, z) in zip(cached, corners.tolist()):
            point.x, point.y, point.z = x, y, z

    markers = naive()
    codec = StampedCodec(PoseStamped, 'device')
    pose = (0.01, 0.02, 0.03, 0.0, 0.0, 0.0, 1.0)
    data = codec.encode(1_700_000_000_000_000_000, pose)

    def pose_message():
        message = PoseStamped()
        message.header.stamp = time_msg(1_700_000_000_000_000_000)
        message.header.frame_id = 'device'
        p, q = message.pose.position, message.pose.orientation
        p.x, p.y, p.z = pose[:3]
        q.x, q.y, q.z, q.w = pose[3:]
        return message

    print(json.dumps({
        'points': POINTS,
        'cloud_build_us': median_us(lambda: point_cloud(positions, organ_ids, 0, 'scene')),
        'cloud_serialize_us': median_us(lambda: serialize_message(cloud)),
        'marker_points': len(corners),
        'marker_encode_us': median_us(lambda: encoder.encode(positions, 0)),
        'marker_naive_build_us': median_us(naive, 10),
        'marker_cached_update_us': median_us(cached_update, 10),
        'marker_serialize_us': median_us(lambda: serialize_message(markers), 10),
        'pose_encode_us': median_us(lambda: codec.encode(1_700_000_000_000_000_000, pose), 1000),
        'pose_decode_us': median_us(lambda: codec.decode(data), 1000),
        'pose_message_serialize_us': median_us(lambda: serialize_message(pose_message()), 1000),
        'pose_deserialize_us': median_us(lambda: deserialize_message(data, PoseStamped), 1000),
    }))


if __name__ == '__main__':
    main()
