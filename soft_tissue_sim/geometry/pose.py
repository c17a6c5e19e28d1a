"""The pose of a tool in the scene frame and its interpolation over a step's motion.

A :class:`Pose` places the tool frame (origin at the tool's reference point, local z axis along
the shaft toward the hand) in the scene frame. Units: metres; quaternions x, y, z, w (ROS
order), rotations from :mod:`.transforms`; positions (3,) and points (k, 3) float, m.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from soft_tissue_sim.errors import InputError
from soft_tissue_sim.jit import JIT

from . import transforms

#: m: no tool pose and no particle lies farther than this from the scene's origin (a larger
#: coordinate is a mistake or a diverged run; at 1e155 m the contact model's arithmetic overflows)
MAX_DISTANCE_M = 1e3


class ToolConfigError(InputError):
    """A tool description (scene ``tool`` section, tool mesh file) or a tool pose that cannot be
    used."""


#: The transforms the kernels of the tools call, compiled (one implementation: :mod:`.transforms`).
jit_quaternion_matrix = numba.njit(**JIT)(transforms.quaternion_matrix)
jit_quaternion_slerp = numba.njit(**JIT)(transforms.quaternion_slerp)


@numba.njit(**JIT)
def pose_at(p0, q0, p1, q1, s):
    """Pose a fraction s (0 to 1) of the way from (p0, q0) to (p1, q1), exact at the ends:
    position (3,), quaternion (4,)."""
    if s == 0.0:
        return p0.copy(), q0.copy()
    if s == 1.0:
        return p1.copy(), q1.copy()
    return (1.0 - s) * p0 + s * p1, jit_quaternion_slerp(q0, q1, s)


@numba.njit(**JIT)
def to_local_at(points, s, p0, q0, p1, q1):
    """points (k, 3) -> tool-frame coordinates at the poses a fraction s (k,) of the way."""
    local = np.empty_like(points)
    for j in range(points.shape[0]):
        c, q = pose_at(p0, q0, p1, q1, s[j])
        r = jit_quaternion_matrix(q)
        for a in range(3):
            local[j, a] = ((points[j, 0] - c[0]) * r[0, a] + (points[j, 1] - c[1]) * r[1, a]
                           + (points[j, 2] - c[2]) * r[2, a])
    return local


@dataclass(frozen=True, eq=False)
class Pose:
    """Pose of the tool frame (its reference point) in the scene frame.

    position : (3,) float, m
    orientation : (4,) float, unit quaternion x, y, z, w (ROS order); normalised on construction
    Non-finite values, a position farther than MAX_DISTANCE_M from the origin or a zero
    quaternion raise :class:`ToolConfigError`.
    """

    position: np.ndarray
    orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        position = np.array(self.position, dtype=np.float64).reshape(3)
        orientation = transforms.normalized_quaternion(self.orientation)
        if orientation is None or not np.all(np.abs(position) <= MAX_DISTANCE_M):
            raise ToolConfigError(f'tool pose is not finite, beyond {MAX_DISTANCE_M:g} m or has '
                                  f'a zero quaternion: position {position}, orientation '
                                  f'{self.orientation}')
        object.__setattr__(self, 'position', position)
        object.__setattr__(self, 'orientation', orientation)

    def rotation(self) -> np.ndarray:
        """(3, 3) float: columns are the tool frame's axes in the scene frame."""
        return jit_quaternion_matrix(self.orientation)

    def interpolate(self, other: Pose, s: float) -> Pose:
        """The pose a fraction ``s`` (0 to 1) of the way to ``other``: linear in position,
        spherical (shorter arc) in orientation; exactly ``self`` at 0 and ``other`` at 1."""
        if s == 1.0:
            return other
        position, orientation = pose_at(self.position, self.orientation, other.position,
                                         other.orientation, float(s))
        return Pose(position, orientation)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """Scene-frame points (k, 3) m -> tool-frame points (k, 3) m."""
        return (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation()

    def to_scene(self, points: np.ndarray) -> np.ndarray:
        """Tool-frame points (k, 3) m -> scene-frame points (k, 3) m."""
        return np.asarray(points, dtype=np.float64) @ self.rotation().T + self.position
