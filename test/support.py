"""Helpers of the tests: stamped messages built from numpy values, a bounded spin, and the swings
of a force.

Positions in metres, forces in newtons, torques in newton-metres, quaternions (x, y, z, w),
stamps in integer nanoseconds.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.experimental import EventsExecutor

from msgs_util.convert import stamp_ns, time_msg, wrench, wrench_from_msg
from msgs_util.nodes import SPIN_TIMEOUT_S


def pose_stamped(position: np.ndarray, quaternion: np.ndarray, stamp: int,
                 frame_id: str) -> PoseStamped:
    """PoseStamped of a pose.

    position : (3,) float, m, in ``frame_id``
    quaternion : (4,) float, x y z w (not normalised here)
    stamp : int, ns
    """
    msg = PoseStamped()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position)
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion)
    return msg


def wrench_stamped(force: np.ndarray, torque: np.ndarray, stamp: int,
                   frame_id: str) -> WrenchStamped:
    """WrenchStamped of force (3,) N and torque (3,) N m in ``frame_id``; stamp : int, ns."""
    msg = WrenchStamped()
    msg.header.stamp = time_msg(stamp)
    msg.header.frame_id = frame_id
    msg.wrench = wrench(force, torque)
    return msg


def wrench_stamped_from_msg(msg: WrenchStamped) -> tuple[np.ndarray, np.ndarray, int, str]:
    """(force (3,) N, torque (3,) N m, stamp ns, frame id) of a WrenchStamped."""
    force, torque = wrench_from_msg(msg.wrench)
    return force, torque, stamp_ns(msg.header.stamp), msg.header.frame_id


def spin_until(executor: EventsExecutor, done: Callable[[], bool], timeout_s: float) -> bool:
    """Spin ``executor`` with ``spin_once()`` until ``done()`` is true or ``timeout_s`` passes.

    Returns done(). Never calls ``EventsExecutor.spin()`` (it hangs in this build).
    """
    deadline = time.monotonic() + timeout_s
    while not done():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return done()
        executor.spin_once(timeout_sec=min(SPIN_TIMEOUT_S, remaining))
    return True


def swings(values: np.ndarray) -> np.ndarray:
    """The swings of a sampled quantity: the changes between its successive reversals.

    values : (k,) float (a force component, N); returns (m,) float, the absolute change of each
    monotone run (flat samples join the run they are in), in order.
    """
    steps = np.diff(np.asarray(values, dtype=float))
    steps = steps[steps != 0.0]
    if not len(steps):
        return np.zeros(0)
    ends = np.flatnonzero(np.diff(np.sign(steps)) != 0) + 1       # first step of each new run
    return np.abs(np.add.reduceat(steps, np.concatenate(([0], ends))))
