"""Device frame -> scene frame: the tool pose from the stylus pose, and the feedback force back.

Pure numpy, no ROS. Two frames are named here: the *device* frame of the stylus poses a driver
publishes (``measured_cp``, metres) and the *scene* frame of the organs (metres).

Position:    p_scene = scale * R p_device + offset, then clamped into the workspace box
Orientation: q_scene = q_anchor * q_R * q_device (q_anchor: identity until a clutch re-anchors it)
Force:       f_device = force_scale * R^T f_scene, and torque likewise (rotation only)

R (quaternion q_R) rotates device-frame vectors into the scene frame; ``scale`` is scene metres per
device metre (a 0.16 m Touch workspace driving a 0.32 m abdomen: scale 2). The force is NOT
divided by the position scale: it is rendered as the simulation computed it, times
``force_scale`` (default 1). A scaled workspace with force_scale 1 therefore makes tissue feel
``scale`` times stiffer per device metre; set force_scale = 1 / scale to keep the apparent
stiffness instead. The device-safety filter (:mod:`.safety`) clamps the result either way.

Clutch: while the clutch is held, the tool stays where it is (position and orientation) while the
stylus moves freely; on release, the offset and the orientation anchor are re-computed so that the
current stylus pose maps onto the held tool pose: the tool does not jump.

Pose jumps: a tool position that moves more than ``max_step`` (m, scene frame) from the previous
tool position in one device sample is approached at ``max_step`` per sample instead (the jump is
reported), so a glitching driver cannot throw the tool through an organ in one step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.transforms import (normalized_quaternion, quaternion_conjugate,
                                                 quaternion_from_rpy, quaternion_matrix,
                                                 quaternion_multiply)

from .checks import check_number


class MappingError(InputError):
    """A device mapping that cannot be used (zero scale, empty workspace, bad rotation)."""


#: A quaternion from a device or a parameter is taken as a rotation only if its norm lies strictly
#: between these: one far from unit length is a broken message or a typo, not a rotation.
UNIT_NORM_RANGE = (0.5, 2.0)


#: The bridge parameters that define the mapping and their defaults, the one source of both
#: (``haptic_bridge`` node): a map that only bounds the tool, to a metre cube about the scene
#: origin, and limits its jumps. config/bridge.yaml overrides them for a Geomagic Touch on the
#: default scene (scale 2, offset, workspace = the scene's field of view).
MAPPING_DEFAULTS: dict[str, Any] = {
    'scale': 1.0, 'rotation_rpy': (0.0, 0.0, 0.0), 'offset': (0.0, 0.0, 0.0),
    'workspace_min': (-0.5, -0.5, -0.5), 'workspace_max': (0.5, 0.5, 0.5),
    'force_scale': 1.0, 'max_step': 0.01}
MAPPING_PARAMETERS = tuple(MAPPING_DEFAULTS)


def check_device_pose(position: np.ndarray, quaternion: np.ndarray, frame: str,
                      device_frame: str) -> tuple[np.ndarray | None, str]:
    """Whether one device sample can drive the tool: (its unit quaternion, '') or (None, why not).

    position : (3,) m; quaternion : (4,) x y z w; frame : its frame id ('' = ``device_frame``)
    """
    if frame not in (device_frame, ''):
        return None, f'in frame {frame!r}, expected {device_frame!r}'
    unit = normalized_quaternion(quaternion, *UNIT_NORM_RANGE)
    if not np.isfinite(position).all() or unit is None:
        return None, 'with NaN/Inf or a non-unit quaternion'
    return unit, ''


@dataclass
class StampOrder:
    """The order of the device pose stamps that the bridge (and re-simulation) takes.

    A stamp earlier than the last accepted one is refused while poses are fresh (the last pose
    was accepted at most ``timeout_ns`` before, in receive time); once they have been stale for
    that long, it starts a new timeline (a restarted driver). Stamp 0 (unstamped) is always
    taken and keeps the last stamp.
    """

    timeout_ns: int
    last_stamp: int = 0                 # ns, stamp of the last accepted pose (0: none)
    last_accepted: int = 0              # ns, receive time of the last accepted pose

    def accept(self, stamp: int, received: int) -> bool:
        """Whether a valid device pose stamped ``stamp`` (int ns), received at ``received``
        (int ns, any monotonic clock), is taken; a pose taken becomes the last accepted."""
        if (stamp and self.last_stamp and stamp < self.last_stamp
                and received - self.last_accepted <= self.timeout_ns):
            return False
        self.last_stamp, self.last_accepted = stamp or self.last_stamp, received
        return True


@dataclass
class MappedPose:
    """One tool pose in the scene frame and what the mapping did to get it.

    position : (3,) m, scene frame; quaternion : (4,) x y z w, scene frame
    clamped : the mapped position lay outside the workspace box and was clamped onto it
    jumped : the position moved more than max_step since the last sample and was slowed down
    held : the clutch was held: this is the held pose, not the stylus's
    """

    position: np.ndarray
    quaternion: np.ndarray
    clamped: bool = False
    jumped: bool = False
    held: bool = False


class DeviceMapping:
    """The device -> scene map with workspace clamp, jump limit and clutch (module docstring).

    The constructor's defaults are the identity map, unbounded and without a jump limit; the
    bridge's defaults are :data:`MAPPING_DEFAULTS` (:meth:`from_parameters`).
    """

    def __init__(self, scale: float = 1.0, rotation: np.ndarray = (0.0, 0.0, 0.0, 1.0),
                 offset: np.ndarray = (0.0, 0.0, 0.0),
                 workspace_min: np.ndarray = (-math.inf,) * 3,
                 workspace_max: np.ndarray = (math.inf,) * 3,
                 force_scale: float = 1.0, max_step: float = math.inf) -> None:
        """
        scale : scene metres per device metre, > 0
        rotation : (4,) x y z w, device -> scene (normalised here)
        offset : (3,) m, scene frame: where the device origin lands
        workspace_min, workspace_max : (3,) m, scene frame, the box the tool is clamped into
        force_scale : > 0, device force per scene force (module docstring)
        max_step : m, scene frame, largest tool move per device sample (inf: no limit)
        """
        rotation = normalized_quaternion(rotation, *UNIT_NORM_RANGE)
        self.workspace_min = np.asarray(workspace_min, dtype=float).reshape(3)
        self.workspace_max = np.asarray(workspace_max, dtype=float).reshape(3)
        self.scale = check_number(MappingError, 'scale', scale)
        self.force_scale = check_number(MappingError, 'force_scale', force_scale)
        if rotation is None:
            raise MappingError('rotation must be a finite quaternion of about unit length')
        if np.isnan(self.workspace_min).any() or np.isnan(self.workspace_max).any() or \
                np.any(self.workspace_min > self.workspace_max):
            raise MappingError(f'workspace_min {self.workspace_min.tolist()} must not exceed '
                               f'workspace_max {self.workspace_max.tolist()}')
        self.max_step = check_number(MappingError, 'max_step', max_step, finite=False)
        self.rotation = rotation
        self.matrix = quaternion_matrix(rotation)             # device -> scene
        self._force_matrix = self.force_scale * self.matrix.T  # scene -> device wrench
        self.offset = np.asarray(offset, dtype=float).reshape(3).copy()
        self.anchor = np.array((0.0, 0.0, 0.0, 1.0))          # scene-frame orientation re-anchor
        self._tool: MappedPose | None = None                  # last tool pose
        self._held = False

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> DeviceMapping:
        """The mapping of the bridge parameters :data:`MAPPING_DEFAULTS` (``rotation_rpy`` in
        rad, fixed-axis roll pitch yaw; the others as the constructor takes them); a parameter
        missing from ``values`` takes its default."""
        values = {**MAPPING_DEFAULTS, **values}
        return cls(scale=values['scale'], rotation=quaternion_from_rpy(*values['rotation_rpy']),
                   offset=values['offset'], workspace_min=values['workspace_min'],
                   workspace_max=values['workspace_max'], force_scale=values['force_scale'],
                   max_step=values['max_step'])

    # --- the pure map ----------------------------------------------------------------------------

    def map_pose(self, position: np.ndarray,
                 quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Device pose -> scene pose with the current offset and anchor (no clamp, no clutch).

        position : (3,) m, device frame; quaternion : (4,) unit, device frame
        """
        p = self.scale * (self.matrix @ position) + self.offset
        q = quaternion_multiply(self.anchor, quaternion_multiply(self.rotation, quaternion))
        return p, q

    def unmap_pose(self, position: np.ndarray,
                   quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scene pose -> device pose: the exact inverse of :meth:`map_pose`."""
        p = self.matrix.T @ ((position - self.offset) / self.scale)
        q = quaternion_multiply(quaternion_conjugate(self.rotation),
                                quaternion_multiply(quaternion_conjugate(self.anchor), quaternion))
        return p, q

    def force_to_device(self, force: np.ndarray,
                        torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scene-frame wrench -> device-frame wrench: force_scale * R^T (rotation only).

        force : (3,) N, scene frame; torque : (3,) N m, scene frame, about the tool point
        """
        return self._force_matrix @ force, self._force_matrix @ torque

    def clamp(self, position: np.ndarray) -> np.ndarray:
        """(3,) scene position clamped into the workspace box."""
        return np.minimum(np.maximum(position, self.workspace_min), self.workspace_max)

    # --- the tool --------------------------------------------------------------------------------

    def update(self, position: np.ndarray, quaternion: np.ndarray,
               clutch: bool = False) -> MappedPose:
        """Tool pose for one device sample.

        position : (3,) m, device frame, finite; quaternion : (4,) unit, device frame
        clutch : the clutch button is held
        """
        if clutch and self._tool is not None:
            self._held = True
            self._tool = MappedPose(self._tool.position, self._tool.quaternion, held=True)
            return self._tool
        if self._held:                                        # released: re-anchor, no jump
            self._held = False
            device_q = quaternion_multiply(self.rotation, quaternion)
            self.anchor = quaternion_multiply(self._tool.quaternion,
                                              quaternion_conjugate(device_q))
            self.offset = self._tool.position - self.scale * (self.matrix @ position)
        target, q = self.map_pose(position, quaternion)
        p = self.clamp(target)
        clamped = bool(np.any(p != target))
        jumped = False
        if self._tool is not None:
            step = p - self._tool.position
            distance = float(np.sqrt(step @ step))
            if distance > self.max_step:
                p = self._tool.position + step * (self.max_step / distance)
                jumped = True
        self._tool = MappedPose(p, q, clamped=clamped, jumped=jumped)
        return self._tool
