"""Surgical tool shapes held by the haptic stylus, and their geometric queries.

The tool frame has its origin at the reference point (whose pose the device reports), its z
axis along the shaft toward the hand; a :class:`~.pose.Pose` places it in the scene frame.

- :class:`SphereTool` (probe tip): a ball of ``radius`` centred on the reference point.
- :class:`CapsuleTool` (probe, closed forceps): all points within ``radius`` of the segment from
  the reference point back along +z by ``length``; the tool tip lies at ``-radius`` on z.
- :class:`MeshTool`: any closed, consistently wound triangle mesh in the tool frame (python-fcl,
  angle-weighted pseudo-normals of :mod:`.proximity`).

Every tool answers :meth:`Tool.signed_distance`, :meth:`Tool.project` and :meth:`Tool.sweep`,
the swept query over one step's motion, which cannot tunnel (sub-steps of ``SUBSTEP_FRACTION``
of the tool's thinnest dimension; docs/physics.md, swept tool queries). Units: metres;
quaternions x, y, z, w (ROS order); points (k, 3) float, m.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Protocol

import fcl
import numba
import numpy as np
import trimesh

from soft_tissue_sim.jit import JIT
from soft_tissue_sim.units import UNITS

from .pose import Pose, ToolConfigError, jit_quaternion_matrix, pose_at, to_local_at
from .proximity import signed_closest_many, surface_topology

#: A sub-step of a swept query moves no tool point by more than this fraction of the tool's
#: thinnest dimension (``min_thickness``): a particle is met at most a quarter of the thickness
#: deep, always through the face that met it.
SUBSTEP_FRACTION = 0.25

#: Bisection steps that locate where, within a sub-step, the tool met a particle.
ENTRY_BISECTIONS = 16

#: Upper bound of sub-steps per swept query. A motion longer than
#: ``MAX_SUBSTEPS * SUBSTEP_FRACTION * min_thickness`` in one step (51 cm for a 1 mm radius) is
#: a jump, not a stroke: it is sampled more coarsely.
MAX_SUBSTEPS = 1024
#: m, the largest size of a tool (radius or length of a sphere or capsule, bounding radius of a
#: mesh): a hand-held instrument; a larger one is a mistake (a mesh in millimetres read as metres)
MAX_TOOL_SIZE_M = 0.5
#: m, the default tool, a sphere of this radius: the spacing of the default scene's surface
#: particles (contact is with the particles: a smaller tool slips in between them when pressed
#: about its radius deep, :mod:`.engine`)
DEFAULT_TOOL_RADIUS = 0.008


@numba.njit(**JIT)
def substep_count(p0, q0, p1, q1, bounding_radius, thickness):
    """Sub-steps of a swept query: no tool point moves more than SUBSTEP_FRACTION * thickness.

    A point at distance r of the reference point moves at most |p1 - p0| + angle * r.
    """
    dot = abs(q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3])
    angle = 2.0 * math.acos(min(dot, 1.0))
    d = p1 - p0
    travel = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) + angle * bounding_radius
    n = math.ceil(travel / (SUBSTEP_FRACTION * thickness))
    return max(1, min(MAX_SUBSTEPS, n))


# --- the tool protocol ----------------------------------------------------------------------

class Tool(Protocol):
    """What the contact code needs of a tool shape (all lengths m, scene frame unless stated).

    bounding_radius : every tool point lies within it of the reference point
    min_thickness : the tool's thinnest dimension (sets the sub-step of swept queries)
    """

    bounding_radius: float
    min_thickness: float

    def signed_distance(self, pose: Pose, points: np.ndarray, limit: float = math.inf
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (k, 3) -> sd (k,) signed distance to the tool surface (negative inside),
        surface (k, 3) the closest tool-surface point, normal (k, 3) the outward unit normal
        there. Points farther than ``limit`` from the tool may get sd = +inf, surface = the point
        and normal = 0 (a tool may skip their exact query)."""

    def project(self, pose: Pose, points: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (k, 3) -> inside (k,) bool; surface (k, 3): the closest tool-surface point for
        inside points, the point itself otherwise; normal (k, 3): the outward unit normal at that
        surface point for inside points, zero otherwise."""

    def sweep(self, positions: np.ndarray, candidates: np.ndarray, pose_from: Pose,
              pose_to: Pose, skin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Swept contact over the motion pose_from -> pose_to (see the module docstring).

        positions : (n, 3) particle positions, held still during the motion
        candidates : (k,) int, ascending indices of the particles that may touch the tool
        skin : m; particles within it outside the surface at pose_from or pose_to count as
            touching there
        returns : indices (c,) int, ascending, of the particles touching the tool at pose_to
            (every candidate inside the tool at pose_to among them, every one the tool passed
            over, and every one touching it at pose_from); their targets (c, 3) on the tool
            surface at pose_to; outward tool normals (c, 3)
        """


def _project_from_signed(points: np.ndarray, sd: np.ndarray, surface: np.ndarray,
                         normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    inside = sd < 0.0
    return (inside, np.where(inside[:, None], surface, points),
            np.where(inside[:, None], normal, 0.0))


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f'points must have shape (k, 3), got {points.shape}')
    return points


def _positive(value: object, name: str) -> float:
    """A positive length (m) of at most MAX_TOOL_SIZE_M; the message starts with the field's
    name."""
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = 0.0 < value <= MAX_TOOL_SIZE_M
    if not ok:
        raise ToolConfigError(f'{name} must be a positive number of metres, at most '
                              f'{MAX_TOOL_SIZE_M:g}, got {value!r}')
    return value


# --- sphere and capsule: numba kernels --------------------------------------------------------

@numba.njit(**JIT)
def _segment_closest(px, py, pz, cx, cy, cz, ax, ay, az, fx, fy, fz, radius, length):
    """Signed distance of p to the points within ``radius`` of the segment c -> c + length a.

    a : unit axis; f : unit fallback normal (perpendicular to a) for a point on the segment.
    returns : (sd, surface x, y, z, normal x, y, z)
    """
    t = (px - cx) * ax + (py - cy) * ay + (pz - cz) * az
    t = min(max(t, 0.0), length)
    sx, sy, sz = cx + t * ax, cy + t * ay, cz + t * az
    dx, dy, dz = px - sx, py - sy, pz - sz
    distance = math.sqrt(dx * dx + dy * dy + dz * dz)
    if distance > 0.0:
        nx, ny, nz = dx / distance, dy / distance, dz / distance
    else:
        nx, ny, nz = fx, fy, fz
    return (distance - radius, sx + radius * nx, sy + radius * ny, sz + radius * nz,
            nx, ny, nz)


@numba.njit(**JIT)
def _segment_signed_many(points, position, rotation, radius, length, sd, surface, normal):
    for i in range(points.shape[0]):
        d, qx, qy, qz, nx, ny, nz = _segment_closest(
            points[i, 0], points[i, 1], points[i, 2], position[0], position[1], position[2],
            rotation[0, 2], rotation[1, 2], rotation[2, 2],
            rotation[0, 0], rotation[1, 0], rotation[2, 0], radius, length)
        sd[i] = d
        surface[i, 0], surface[i, 1], surface[i, 2] = qx, qy, qz
        normal[i, 0], normal[i, 1], normal[i, 2] = nx, ny, nz


@numba.njit(**JIT)
def _sweep_window(px, py, pz, p0, p1, reach, n):
    """Sub-steps k_lo..k_hi (of 0..n) in which the reference point, moving linearly from p0 to
    p1, comes within ``reach`` of p (a conservative cover); k_lo > k_hi if it never does."""
    dx, dy, dz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    wx, wy, wz = px - p0[0], py - p0[1], pz - p0[2]
    dd = dx * dx + dy * dy + dz * dz
    cc = wx * wx + wy * wy + wz * wz - reach * reach
    if dd == 0.0:
        return (0, n) if cc <= 0.0 else (1, 0)
    b = wx * dx + wy * dy + wz * dz
    disc = b * b - dd * cc
    if disc < 0.0:
        return 1, 0
    root = math.sqrt(disc)
    s_lo, s_hi = (b - root) / dd, (b + root) / dd
    if s_hi < 0.0 or s_lo > 1.0:
        return 1, 0
    return int(math.floor(max(s_lo, 0.0) * n)), int(math.ceil(min(s_hi, 1.0) * n))


@numba.njit(**JIT)
def _sweep_windows(positions, candidates, p0, p1, reach, n, k_lo, k_hi):
    for j in range(candidates.shape[0]):
        i = candidates[j]
        k_lo[j], k_hi[j] = _sweep_window(positions[i, 0], positions[i, 1], positions[i, 2],
                                         p0, p1, reach, n)


@numba.njit(inline='always', **JIT)
def _carry(x, y, z, c_from, r_from, c_to, r_to):
    """The scene point (x, y, z) fixed to the tool frame, moved from one pose to another; with
    c_* = 0 this turns directions."""
    dx, dy, dz = x - c_from[0], y - c_from[1], z - c_from[2]
    lx = r_from[0, 0] * dx + r_from[1, 0] * dy + r_from[2, 0] * dz
    ly = r_from[0, 1] * dx + r_from[1, 1] * dy + r_from[2, 1] * dz
    lz = r_from[0, 2] * dx + r_from[1, 2] * dy + r_from[2, 2] * dz
    return (c_to[0] + r_to[0, 0] * lx + r_to[0, 1] * ly + r_to[0, 2] * lz,
            c_to[1] + r_to[1, 0] * lx + r_to[1, 1] * ly + r_to[1, 2] * lz,
            c_to[2] + r_to[2, 0] * lx + r_to[2, 1] * ly + r_to[2, 2] * lz)


@numba.njit(**JIT)
def _segment_sweep(positions, candidates, p0, q0, p1, q1, radius, length, bounding_radius,
                   skin, out_index, out_target, out_normal):
    """The swept query of :meth:`Tool.sweep` for a sphere or capsule; returns the contact count."""
    n = substep_count(p0, q0, p1, q1, bounding_radius, 2.0 * radius)
    centres = np.empty((n + 1, 3))
    rotations = np.empty((n + 1, 3, 3))
    for k in range(n + 1):
        centres[k], q = pose_at(p0, q0, p1, q1, k / n)
        rotations[k] = jit_quaternion_matrix(q)
    zero = np.zeros(3)
    count = 0
    for j in range(candidates.shape[0]):
        i = candidates[j]
        px, py, pz = positions[i, 0], positions[i, 1], positions[i, 2]
        k_lo, k_hi = _sweep_window(px, py, pz, p0, p1, bounding_radius + skin, n)
        held = False
        # k = n + 1 is the end pose again, for a held particle's own position (below)
        for k in range(k_lo, n + 2):
            if not held and k > k_hi:
                break
            c, r = centres[min(k, n)], rotations[min(k, n)]
            d, sx, sy, sz, nx, ny, nz = _segment_closest(
                px, py, pz, c[0], c[1], c[2], r[0, 2], r[1, 2], r[2, 2], r[0, 0], r[1, 0],
                r[2, 0], radius, length)
            if k == 0:  # touching or inside at the start: slides on the surface from here on
                held = d <= skin
                continue
            if held or d >= 0.0:
                if k < n:
                    if d < 0.0:
                        px, py, pz = sx, sy, sz
                    continue
                if d > skin and k == n:
                    if held:  # the tool drew back from where it slid: the particle's own
                        # position decides (tissue that relaxed into the tool, or follows it)
                        px, py, pz = positions[i, 0], positions[i, 1], positions[i, 2]
                        continue
                    break
            else:  # met during the motion: carried with the tool from where it met it
                lo, hi = (k - 1) / n, k / n
                for _ in range(ENTRY_BISECTIONS):
                    mid = 0.5 * (lo + hi)
                    c, q = pose_at(p0, q0, p1, q1, mid)
                    r = jit_quaternion_matrix(q)
                    if _segment_closest(px, py, pz, c[0], c[1], c[2], r[0, 2], r[1, 2], r[2, 2],
                                        r[0, 0], r[1, 0], r[2, 0], radius, length)[0] < 0.0:
                        hi = mid
                    else:
                        lo = mid
                c, q = pose_at(p0, q0, p1, q1, hi)
                r = jit_quaternion_matrix(q)
                d, sx, sy, sz, nx, ny, nz = _segment_closest(
                    px, py, pz, c[0], c[1], c[2], r[0, 2], r[1, 2], r[2, 2], r[0, 0], r[1, 0],
                    r[2, 0], radius, length)
                nx, ny, nz = _carry(nx, ny, nz, zero, r, zero, rotations[n])
                sx, sy, sz = _carry(sx, sy, sz, c, r, centres[n], rotations[n])
            out_index[count] = i
            out_target[count, 0], out_target[count, 1], out_target[count, 2] = sx, sy, sz
            out_normal[count, 0], out_normal[count, 1], out_normal[count, 2] = nx, ny, nz
            count += 1
            break
    return count


class _RoundedSegment:
    """Points within ``radius`` of the segment from the reference point along +z by ``length``."""

    radius: float
    length: float

    @property
    def bounding_radius(self) -> float:
        return self.length + self.radius

    @property
    def min_thickness(self) -> float:
        return 2.0 * self.radius

    def signed_distance(self, pose: Pose, points: np.ndarray, limit: float = math.inf
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        points = _check_points(points)
        sd = np.empty(len(points))
        surface, normal = np.empty_like(points), np.empty_like(points)
        _segment_signed_many(points, pose.position, pose.rotation(), self.radius, self.length,
                             sd, surface, normal)
        return sd, surface, normal

    def project(self, pose: Pose, points: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        points = _check_points(points)
        return _project_from_signed(points, *self.signed_distance(pose, points))

    def sweep(self, positions: np.ndarray, candidates: np.ndarray, pose_from: Pose,
              pose_to: Pose, skin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = len(candidates)
        index, target, normal = np.empty(k, np.int64), np.empty((k, 3)), np.empty((k, 3))
        count = _segment_sweep(positions, candidates, pose_from.position, pose_from.orientation,
                               pose_to.position, pose_to.orientation, self.radius, self.length,
                               self.bounding_radius, skin, index, target, normal)
        return index[:count], target[:count], normal[:count]


@dataclass(frozen=True)
class SphereTool(_RoundedSegment):
    """A ball of ``radius`` (m) centred on the reference point."""

    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, 'radius', _positive(self.radius, 'radius'))

    @property
    def length(self) -> float:
        return 0.0


@dataclass(frozen=True)
class CapsuleTool(_RoundedSegment):
    """Points within ``radius`` (m) of the segment from the reference point (the centre of the
    tip hemisphere) back along the tool's +z axis by ``length`` (m)."""

    radius: float
    length: float

    def __post_init__(self) -> None:
        object.__setattr__(self, 'radius', _positive(self.radius, 'radius'))
        object.__setattr__(self, 'length', _positive(self.length, 'length'))


# --- closed triangle mesh through python-fcl --------------------------------------------------

class MeshTool:
    """A closed, consistently wound triangle mesh in the tool frame (reference point = origin).

    vertices : (v, 3) float, m, tool frame (duplicates, as in STL files, are merged)
    faces : (f, 3) int
    name : for messages (the file it came from)
    A mesh that is not watertight or not consistently wound is refused with
    :class:`ToolConfigError`; one wound inward is flipped.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, name: str = 'tool mesh') -> None:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if (vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2
                or faces.shape[1] != 3 or len(faces) < 4):
            raise ToolConfigError(f'{name}: a tool mesh needs vertices (v, 3) and at least 4 '
                                  f'triangles (f, 3), got {vertices.shape} and {faces.shape}')
        if not np.all(np.isfinite(vertices)):
            raise ToolConfigError(f'{name}: the tool mesh has non-finite vertex coordinates')
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ToolConfigError(f'{name}: tool mesh faces index vertices that do not exist')
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        if not mesh.is_watertight:
            open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
            raise ToolConfigError(f'{name}: the tool mesh is not watertight ({open_edges} open '
                                  'edges); a tool must be a closed surface')
        if not mesh.is_winding_consistent:
            raise ToolConfigError(f'{name}: the tool mesh has inconsistent triangle winding')
        if mesh.volume < 0:
            mesh.invert()
        self.name = name
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        self.bounding_radius = float(np.linalg.norm(self.vertices, axis=1).max())
        if self.bounding_radius > MAX_TOOL_SIZE_M:
            raise ToolConfigError(f'{name}: the tool mesh reaches {self.bounding_radius:.3g} m '
                                  f'from its reference point, more than {MAX_TOOL_SIZE_M:g} m '
                                  '(given in another unit?)')
        self.min_thickness = _thickness(mesh)
        self._lower, self._upper = self.vertices.min(axis=0), self.vertices.max(axis=0)
        self._topology = surface_topology(self.faces, len(self.vertices))
        bvh = fcl.BVHModel()
        bvh.beginModel(len(self.vertices), len(self.faces))
        bvh.addSubModel(self.vertices, self.faces)
        bvh.endModel()
        self._object = fcl.CollisionObject(bvh, fcl.Transform())
        self._probe = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())
        self._request = fcl.DistanceRequest(enable_nearest_points=False)

    def _signed_local(self, local: np.ndarray, limit: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`signed_distance` in the tool frame."""
        sd = np.full(len(local), np.inf)
        surface, normal = local.copy(), np.zeros_like(local)
        near = np.flatnonzero(np.all((local >= self._lower - limit)
                                     & (local <= self._upper + limit), axis=1))
        if len(near) == 0:
            return sd, surface, normal
        closest = np.empty(len(near), dtype=np.int64)
        for j, point in enumerate(local[near]):
            self._probe.setTranslation(point)
            result = fcl.DistanceResult()
            fcl.distance(self._object, self._probe, self._request, result)
            closest[j] = result.b1
        sd_near, surface_near, normal_near = (np.empty(len(near)), np.empty((len(near), 3)),
                                              np.empty((len(near), 3)))
        signed_closest_many(np.ascontiguousarray(local[near]), closest, self.vertices, self.faces,
                            *self._topology, sd_near, surface_near, normal_near)
        sd[near], surface[near], normal[near] = sd_near, surface_near, normal_near
        return sd, surface, normal

    def signed_distance(self, pose: Pose, points: np.ndarray, limit: float = math.inf
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        points = _check_points(points)
        rotation = pose.rotation()
        sd, surface, normal = self._signed_local(pose.to_local(points), limit)
        far = ~np.isfinite(sd)
        surface = surface @ rotation.T + pose.position
        surface[far] = points[far]
        return sd, surface, normal @ rotation.T

    def project(self, pose: Pose, points: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        points = _check_points(points)
        return _project_from_signed(points, *self.signed_distance(pose, points, limit=0.0))

    def sweep(self, positions: np.ndarray, candidates: np.ndarray, pose_from: Pose,
              pose_to: Pose, skin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`Tool.sweep`, sub-step by sub-step over the particles near the motion (the
        same rules as the sphere and capsule kernel, vectorised over particles)."""
        n = substep_count(pose_from.position, pose_from.orientation, pose_to.position,
                          pose_to.orientation, self.bounding_radius, self.min_thickness)
        k_lo = np.empty(len(candidates), np.int64)
        k_hi = np.empty(len(candidates), np.int64)
        _sweep_windows(positions, candidates, pose_from.position, pose_to.position,
                       self.bounding_radius + skin, n, k_lo, k_hi)
        near = k_lo <= k_hi
        index, k_lo, k_hi = candidates[near], k_lo[near], k_hi[near]
        points = positions[index]
        held = np.zeros(len(index), dtype=bool)   # touching or inside at the start: slides
        found = np.zeros(len(index), dtype=bool)  # done: touching at the end
        target, normal = np.empty((len(index), 3)), np.empty((len(index), 3))
        for k in range(int(k_lo.min()) if len(index) else n + 1, n + 1):
            active = np.flatnonzero((k >= k_lo) & ~found & (held | (k <= k_hi)))
            if len(active) == 0:
                continue
            pose = pose_from.interpolate(pose_to, k / n)
            sd, surface, normals = self.signed_distance(pose, points[active],
                                                        limit=skin if k in (0, n) else 0.0)
            inside = sd < 0.0
            if k == 0:  # touching or inside at the start: slides on the surface from here on
                held[active[sd <= skin]] = True
                continue
            was_held = held[active]
            met = active[~was_held & inside]  # carried with the tool from where it met it
            if len(met):
                found[met] = True
                target[met], normal[met] = self._entry(points[met], k, n, pose_from, pose_to)
            if k == n:
                hit = (was_held | ~inside) & (sd <= skin)
                found[active[hit]] = True
                target[active[hit]], normal[active[hit]] = surface[hit], normals[hit]
                # the tool drew back from where they slid: the particles' own positions decide
                # (tissue that relaxed into the tool, or follows it)
                left = active[was_held & (sd > skin)]
                if len(left):
                    _, own_surface, own_normal = self.signed_distance(pose, positions[index[left]])
                    found[left] = True
                    target[left], normal[left] = own_surface, own_normal
            else:
                slide = was_held & inside
                points[active[slide]] = surface[slide]
        return index[found], target[found], normal[found]


    def _entry(self, points: np.ndarray, k: int, n: int, pose_from: Pose, pose_to: Pose
               ) -> tuple[np.ndarray, np.ndarray]:
        """Where the tool met points (m, 3) that it did not hold at sub-step k - 1 and holds at
        sub-step k, carried to pose_to: targets (m, 3), normals (m, 3)."""
        ends = (pose_from.position, pose_from.orientation, pose_to.position, pose_to.orientation)
        lo, hi = np.full(len(points), (k - 1) / n), np.full(len(points), k / n)
        for _ in range(ENTRY_BISECTIONS):
            mid = 0.5 * (lo + hi)
            inside = self._signed_local(to_local_at(points, mid, *ends), 0.0)[0] < 0.0
            hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
        _, surface, normal = self._signed_local(to_local_at(points, hi, *ends), math.inf)
        rotation = pose_to.rotation()
        return surface @ rotation.T + pose_to.position, normal @ rotation.T


def _thickness(mesh: trimesh.Trimesh) -> float:
    """Thinnest dimension of a closed mesh, m: the shortest inward ray from a face centre to the
    opposite surface, and at most the smallest extent of its oriented bounding box."""
    extent = float(np.min(mesh.bounding_box_oriented.primitive.extents))
    normals = mesh.face_normals
    origins = mesh.triangles_center
    locations, ray, triangle = mesh.ray.intersects_location(origins, -normals,
                                                             multiple_hits=True)
    other = triangle != ray  # the ray starts on its own face
    if not other.any():
        return extent
    lengths = np.einsum('ij,ij->i', locations[other] - origins[ray[other]], -normals[ray[other]])
    lengths = lengths[lengths > 1e-9 * extent]
    return float(min(extent, lengths.min())) if len(lengths) else extent


# --- configuration ----------------------------------------------------------------------------

_FIELDS = {'sphere': ('radius',), 'capsule': ('radius', 'length'), 'mesh': ('path', 'units')}


def load_tool_mesh(path: str | os.PathLike, units: str = 'm') -> MeshTool:
    """Read a closed tool mesh (any format trimesh reads: STL, OBJ, PLY, OFF), in ``units``
    (m, cm or mm), given in the tool frame."""
    path = Path(path)
    if units not in UNITS:
        raise ToolConfigError(f'units must be one of {", ".join(UNITS)}, got {units!r}')
    try:
        mesh = trimesh.load(path, force='mesh', process=True)
    except Exception as exc:  # trimesh's loaders raise many types for missing or broken files
        raise ToolConfigError(f'{path}: cannot read the tool mesh ({exc})') from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ToolConfigError(f'{path}: the file holds no triangles')
    return MeshTool(mesh.vertices * UNITS[units], mesh.faces, name=str(path))


def tool_from_config(cfg: dict, where: str = 'tool', base: str | os.PathLike | None = None
                     ) -> Tool:
    """The tool a configuration describes.

    cfg : ``{'shape': 'sphere', 'radius': 0.005}``, ``{'shape': 'capsule', 'radius': 0.003,
        'length': 0.02}`` or ``{'shape': 'mesh', 'path': 'tool.stl', 'units': 'mm'}`` (lengths m;
        ``units`` defaults to m)
    where : the configuration's place, used in messages (``tool.radius must be ...``)
    base : folder that a relative mesh path is resolved against (default: the working folder)
    Bad configuration raises :class:`ToolConfigError` naming the field.
    """
    if not isinstance(cfg, dict):
        raise ToolConfigError(f'{where} must be a mapping with a shape field, got {cfg!r}')
    shape = cfg.get('shape')
    if shape not in _FIELDS:
        raise ToolConfigError(f'{where}.shape must be one of {", ".join(_FIELDS)}, '
                              f'got {shape!r}')
    for key in cfg:
        if key != 'shape' and key not in _FIELDS[shape]:
            raise ToolConfigError(f'{where}.{key} is not a field of a {shape} tool '
                                  f'(fields: shape, {", ".join(_FIELDS[shape])})')
    required = [key for key in _FIELDS[shape] if key != 'units']
    for key in required:
        if key not in cfg:
            raise ToolConfigError(f'{where}.{key} is missing (a {shape} tool needs '
                                  f'{", ".join(required)})')
    try:
        if shape == 'sphere':
            return SphereTool(cfg['radius'])
        if shape == 'capsule':
            return CapsuleTool(cfg['radius'], cfg['length'])
        if not isinstance(cfg['path'], (str, os.PathLike)):
            raise ToolConfigError(f'path must be a file name, got {cfg["path"]!r}')
        path = Path(cfg['path'])
        if base is not None and not path.is_absolute():
            path = Path(base) / path
        return load_tool_mesh(path, cfg.get('units', 'm'))
    except ToolConfigError as exc:
        message = str(exc)
        if message.split(' ', 1)[0] in _FIELDS[shape]:
            raise ToolConfigError(f'{where}.{message}') from None
        raise ToolConfigError(f'{where}: {message}') from None


#: The shapes of :func:`tool_for_parameters`, and the simulator's parameters of its tool.
TOOL_SHAPES = ('sphere', 'capsule', 'mesh')
TOOL_PARAMETERS = ('tool_shape', 'tool_radius', 'tool_length', 'tool_mesh', 'tool_mesh_units')


def tool_for_parameters(values: Mapping[str, Any], node: str = 'simulator') -> Tool:
    """The tool of the simulator parameters :data:`TOOL_PARAMETERS` (also those a session
    recorded: re-simulation).

    Raises ToolConfigError for a shape that is not one of :data:`TOOL_SHAPES`, a mesh shape
    without a mesh or a bad value (from :func:`tool_from_config`).
    """
    shape = values['tool_shape']
    if shape not in TOOL_SHAPES:
        raise ToolConfigError(f'{node}: parameter tool_shape must be one of '
                              f'{", ".join(TOOL_SHAPES)}, got {shape!r}')
    if shape == 'mesh' and not values['tool_mesh']:
        raise ToolConfigError(f'{node}: parameter tool_mesh must name a closed mesh file when '
                              'tool_shape is mesh')
    radius = values['tool_radius']
    return tool_from_config({'sphere': {'shape': shape, 'radius': radius},
                             'capsule': {'shape': shape, 'radius': radius,
                                         'length': values['tool_length']},
                             'mesh': {'shape': shape, 'path': values['tool_mesh'],
                                      'units': values['tool_mesh_units']}}[shape], where='tool')
