"""Collision detection of the simulation loop (MODEL.md section 5, steps 3-4).

- :class:`ToolContact`: the surgical tool against the tissue. The candidates are the model's
  surface particles that are not fixed; a swept query over the tool's motion of one step returns
  the particles the tool touches at the end of the step and their targets on the tool surface
  (displacement-driven contact: the engine sets those particles there instead of integrating
  them). No tunnelling: see :meth:`.tools.Tool.sweep`.
- :class:`TissueCollision`: soft tissue against soft tissue. Surface particles of each organ that
  penetrate the current (deformed) surface of another organ deeper than a tolerance are pushed
  back to it and lose the inward part of their velocity. Signs come from angle-weighted
  pseudo-normals (:mod:`.proximity`).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .model import TissueModel
from .proximity import closest_on_triangle, signed_closest, surface_topology
from .tools import Pose, Tool

_JIT = dict(cache=True, nogil=True, error_model='numpy')


class ToolContact:
    """Displacement-driven contact of one tool with the tissue of ``model``.

    skin : m; particles within this distance outside the tool surface at the end of a step still
        count as touching (a particle the engine left exactly on the surface stays in contact
        whatever the rounding)

    Call :meth:`update` once per physics step with the particle positions at the start of the
    step (the previous step's result, contact particles at their previous targets) and the tool
    pose of the previous step and of this one.
    """

    def __init__(self, model: TissueModel, tool: Tool, skin: float = 1e-9) -> None:
        self.model = model
        self.tool = tool
        self.skin = float(skin)
        surface = np.unique(model.surface_triangles)
        #: (k,) int, ascending: the particles the tool can touch (surface, not fixed)
        self.candidates = np.ascontiguousarray(surface[~model.fixed[surface]], dtype=np.int64)

    def update(self, positions: np.ndarray, pose_from: Pose, pose_to: Pose
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Swept query over the tool motion pose_from -> pose_to (no tunnelling).

        positions : (n, 3) float, m, scene frame; not modified
        returns : indices (c,) int, ascending, of the particles the tool touches at pose_to;
            their targets on the tool surface (c, 3) m; the outward tool normals there (c, 3).
            A particle that the tool met during the motion is carried on the face that met it,
            so its target is on the side the tool came from, never behind the tool.
        """
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        return self.tool.sweep(positions, self.candidates, pose_from, pose_to, self.skin)


# --- tissue against tissue --------------------------------------------------------------------

@numba.njit(**_JIT)
def _longest_edge(x, triangles, start, stop):
    """Longest edge of triangles[start:stop], m."""
    longest = 0.0
    for t in range(start, stop):
        for j in range(3):
            a, b = triangles[t, j], triangles[t, (j + 1) % 3]
            d2 = (x[a, 0] - x[b, 0]) ** 2 + (x[a, 1] - x[b, 1]) ** 2 + (x[a, 2] - x[b, 2]) ** 2
            longest = max(longest, d2)
    return math.sqrt(longest)


@numba.njit(**_JIT)
def _grow(a):
    """``a`` copied into an array twice as long."""
    grown = np.empty(2 * a.shape[0], dtype=a.dtype)
    grown[:a.shape[0]] = a
    return grown


@numba.njit(**_JIT)
def _pair_lists(x, particles, movable, vertices, triangles, vertex_offsets, vertex_triangles,
                radius, slack, reach, margin):
    """Candidate lists of the surface particles of one organ against another organ's surface.

    particles : (k,) int, surface particles of this organ; movable : (k,) bool
    vertices : (m,) int, surface vertices of the other organ (its triangles are those around them)
    radius : m, list the other's triangles within it of each movable particle
    slack : m, longest triangle edge of either organ
    returns : entry particles (e,) int, CSR offsets (e + 1,) int and triangles of the lists, and
        the displacement allowance (k,) m of each particle: margin, or half its distance to the
        other organ less slack and reach when that is larger
    """
    h = radius + slack  # grid cell: every vertex within radius + slack is in the 27 cells around
    lo = np.empty(3)
    hi = np.empty(3)
    for d in range(3):
        lo[d], hi[d] = math.inf, -math.inf
        for v in vertices:
            lo[d] = min(lo[d], x[v, d])
            hi[d] = max(hi[d], x[v, d])
    while True:  # at most 64 cells a side
        dims = np.array([int((hi[d] - lo[d]) / h) + 1 for d in range(3)])
        if dims.max() <= 64:
            break
        h *= 2.0
    cells = dims[0] * dims[1] * dims[2]
    cell_of = np.empty(vertices.shape[0], dtype=np.int64)
    start = np.zeros(cells + 1, dtype=np.int64)
    for m in range(vertices.shape[0]):
        v = vertices[m]
        ci = min(dims[0] - 1, int((x[v, 0] - lo[0]) / h))
        cj = min(dims[1] - 1, int((x[v, 1] - lo[1]) / h))
        ck = min(dims[2] - 1, int((x[v, 2] - lo[2]) / h))
        cell_of[m] = ci + dims[0] * (cj + dims[1] * ck)
        start[cell_of[m] + 1] += 1
    for c in range(cells):
        start[c + 1] += start[c]
    # prefix[k, j, i]: vertices in the cells below (i, j, k), to count any box of cells at once
    prefix = np.zeros((dims[2] + 1, dims[1] + 1, dims[0] + 1), dtype=np.int64)
    for kk in range(dims[2]):
        for jj in range(dims[1]):
            for ii in range(dims[0]):
                c = ii + dims[0] * (jj + dims[1] * kk)
                prefix[kk + 1, jj + 1, ii + 1] = (
                    start[c + 1] - start[c] + prefix[kk, jj + 1, ii + 1]
                    + prefix[kk + 1, jj, ii + 1] + prefix[kk + 1, jj + 1, ii]
                    - prefix[kk, jj, ii + 1] - prefix[kk, jj + 1, ii] - prefix[kk + 1, jj, ii]
                    + prefix[kk, jj, ii])
    fill = start[:-1].copy()
    in_cell = np.empty(vertices.shape[0], dtype=np.int64)
    for m in range(vertices.shape[0]):  # counting sort: vertices of cell c, in input order
        in_cell[fill[cell_of[m]]] = vertices[m]
        fill[cell_of[m]] += 1

    near2 = (radius + slack) ** 2
    r2 = radius * radius
    stamp = np.full(triangles.shape[0], -1, dtype=np.int64)
    entry_particle = np.empty(1024, dtype=np.int64)
    entry_offsets = np.zeros(1024, dtype=np.int64)
    entry_triangles = np.empty(16384, dtype=np.int64)
    entries = 0
    count = 0
    allowance = np.empty(particles.shape[0])
    for j in range(particles.shape[0]):
        i = particles[j]
        px, py, pz = x[i, 0], x[i, 1], x[i, 2]
        ci = int(math.floor((px - lo[0]) / h))
        cj = int(math.floor((py - lo[1]) / h))
        ck = int(math.floor((pz - lo[2]) / h))
        first = count
        best2 = math.inf
        for kk in range(max(0, ck - 1), min(dims[2], ck + 2)):
            for jj in range(max(0, cj - 1), min(dims[1], cj + 2)):
                for ii in range(max(0, ci - 1), min(dims[0], ci + 2)):
                    c = ii + dims[0] * (jj + dims[1] * kk)
                    for m in range(start[c], start[c + 1]):
                        v = in_cell[m]
                        d2 = (px - x[v, 0]) ** 2 + (py - x[v, 1]) ** 2 + (pz - x[v, 2]) ** 2
                        best2 = min(best2, d2)
                        if not movable[j] or d2 > near2:
                            continue
                        for k in range(vertex_offsets[v], vertex_offsets[v + 1]):
                            t = vertex_triangles[k]
                            if stamp[t] == j:
                                continue
                            stamp[t] = j
                            a, b, e = triangles[t, 0], triangles[t, 1], triangles[t, 2]
                            qx, qy, qz, _ = closest_on_triangle(
                                px, py, pz, x[a, 0], x[a, 1], x[a, 2], x[b, 0], x[b, 1],
                                x[b, 2], x[e, 0], x[e, 1], x[e, 2])
                            if (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2 <= r2:
                                if count == entry_triangles.shape[0]:
                                    entry_triangles = _grow(entry_triangles)
                                entry_triangles[count] = t
                                count += 1
        if count > first:
            if entries + 1 == entry_particle.shape[0]:
                entry_particle = _grow(entry_particle)
                entry_offsets = _grow(entry_offsets)
            entry_particle[entries] = i
            entry_offsets[entries + 1] = count
            entries += 1
        # distance to the other organ's nearest vertex: exact if within h (the 27 cells hold
        # every vertex that close), else at least r h for the largest cube of 2 r + 1 cells
        # around p that holds no vertex, and never less than the distance to its bounding box
        if best2 <= h * h:
            gap = math.sqrt(best2)
        elif best2 < math.inf:
            gap = h
        else:
            empty, full = 1, max(dims[0], dims[1], dims[2]) + max(abs(ci), abs(cj), abs(ck)) + 1
            while full - empty > 1:  # the cube of radius ``empty`` holds no vertex
                r = (empty + full) // 2
                i0, i1 = min(dims[0], max(0, ci - r)), min(dims[0], max(0, ci + r + 1))
                j0, j1 = min(dims[1], max(0, cj - r)), min(dims[1], max(0, cj + r + 1))
                k0, k1 = min(dims[2], max(0, ck - r)), min(dims[2], max(0, ck + r + 1))
                inside = (prefix[k1, j1, i1] - prefix[k0, j1, i1] - prefix[k1, j0, i1]
                          - prefix[k1, j1, i0] + prefix[k0, j0, i1] + prefix[k0, j1, i0]
                          + prefix[k1, j0, i0] - prefix[k0, j0, i0])
                if inside == 0:
                    empty = r
                else:
                    full = r
            gap = empty * h
        box2 = (max(0.0, lo[0] - px, px - hi[0]) ** 2 + max(0.0, lo[1] - py, py - hi[1]) ** 2
                + max(0.0, lo[2] - pz, pz - hi[2]) ** 2)
        gap = max(gap, math.sqrt(box2))
        allowance[j] = max(margin, 0.5 * (gap - slack - reach))
    return (entry_particle[:entries].copy(), entry_offsets[:entries + 1].copy(),
            entry_triangles[:count].copy(), allowance)


@numba.njit(inline='always', **_JIT)
def _closest_in_list(x, i, tris, start, stop, triangles):
    """Triangle of tris[start:stop] closest to particle i and the squared distance to it."""
    best, best_t = math.inf, -1
    px, py, pz = x[i, 0], x[i, 1], x[i, 2]
    for k in range(start, stop):
        t = tris[k]
        a, b, c = triangles[t, 0], triangles[t, 1], triangles[t, 2]
        qx, qy, qz, _ = closest_on_triangle(px, py, pz, x[a, 0], x[a, 1], x[a, 2],
                                            x[b, 0], x[b, 1], x[b, 2], x[c, 0], x[c, 1], x[c, 2])
        d2 = (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2
        if d2 < best:
            best, best_t = d2, t
    return best, best_t


@numba.njit(**_JIT)
def _entry_depths(x, entry_particle, entry_offsets, entry_triangles, triangles, neighbours,
                  vertex_offsets, vertex_triangles, reach):
    """Signed distance of each entry's particle to its organ's surface (0 beyond ``reach``)."""
    depth = np.zeros(entry_particle.shape[0])
    for e in range(entry_particle.shape[0]):
        i = entry_particle[e]
        d2, t = _closest_in_list(x, i, entry_triangles, entry_offsets[e], entry_offsets[e + 1],
                                 triangles)
        if t >= 0 and d2 <= reach * reach:
            depth[e] = signed_closest(x[i, 0], x[i, 1], x[i, 2], x, triangles, neighbours,
                                      vertex_offsets, vertex_triangles, t)[0]
    return depth


@numba.njit(**_JIT)
def _resolve(x, v, blocked, watch, watch_reference, watch_allowance2, entry_particle,
             entry_offsets, entry_triangles, entry_floor, triangles, neighbours, vertex_offsets,
             vertex_triangles, reach, tolerance, moved):
    """Push penetrating particles out, in place (Gauss-Seidel: entries in order).

    blocked : (n,) uint8, 1 for particles not to move; used as scratch, restored on return
    returns : the number of distinct particles moved, or -1 (nothing changed) if a watched
        particle has moved farther than its allowance since the candidate lists were built
    """
    for k in range(watch.shape[0]):
        i = watch[k]
        d2 = ((x[i, 0] - watch_reference[k, 0]) ** 2 + (x[i, 1] - watch_reference[k, 1]) ** 2
              + (x[i, 2] - watch_reference[k, 2]) ** 2)
        if d2 > watch_allowance2[k]:
            return -1
    count = 0
    for e in range(entry_particle.shape[0]):
        i = entry_particle[e]
        if blocked[i] == 1:
            continue
        d2, t = _closest_in_list(x, i, entry_triangles, entry_offsets[e], entry_offsets[e + 1],
                                 triangles)
        floor = entry_floor[e]
        if t < 0 or d2 > reach * reach or (floor == 0.0 and d2 <= tolerance * tolerance):
            continue
        sd, qx, qy, qz, nx, ny, nz = signed_closest(x[i, 0], x[i, 1], x[i, 2], x, triangles,
                                                    neighbours, vertex_offsets,
                                                    vertex_triangles, t)
        if sd >= floor - tolerance:
            continue
        x[i, 0], x[i, 1], x[i, 2] = qx + floor * nx, qy + floor * ny, qz + floor * nz
        vn = v[i, 0] * nx + v[i, 1] * ny + v[i, 2] * nz
        if vn < 0.0:
            v[i, 0] -= vn * nx
            v[i, 1] -= vn * ny
            v[i, 2] -= vn * nz
        moved[count] = i
        count += 1
    distinct = 0  # a particle pushed out of two organs counts once
    for k in range(count):
        if blocked[moved[k]] == 0:
            blocked[moved[k]] = 2
            distinct += 1
    for k in range(count):
        blocked[moved[k]] = 0
    return distinct


class TissueCollision:
    """Soft organs of ``model`` against each other (they share one particle array).

    Each movable (not fixed) surface particle of an organ is tested against the current surface
    triangles of every other organ near it. A particle whose signed distance is below
    ``floor - tolerance`` is moved to depth ``floor`` (normally onto the surface) along the
    other organ's outward normal, and the inward normal component of its velocity is removed.
    ``floor`` is the particle's depth in the rest state if it already overlapped the other organ
    there (organ meshes from segmentation often overlap slightly at an interface, where interface
    springs hold the particles at their rest gap), else 0. Particles are processed in a fixed
    order and each sees the positions already corrected (Gauss-Seidel), so two organs that
    overlap are not both pushed back the full depth.

    tolerance : m, penetration tolerated before a particle is moved
    reach : m, deeper penetrations are not seen (a deeper one means the step was far too coarse);
        it also bounds the rest overlap that is recognised
    margin : m. For each pair of organs whose surfaces' bounding boxes come within
        reach + 2 margin, each surface particle gets a list of the other organ's triangles within
        reach + 2 margin of it; the lists are rebuilt when a surface particle has moved farther
        than its allowance since: margin near the other organ, about half its distance to it
        farther away, so pressing an organ far from its neighbours rarely triggers a rebuild.
        Organs far apart cost only that displacement check; a one-organ model costs nothing.
    """

    def __init__(self, model: TissueModel, tolerance: float = 1e-4, reach: float = 2e-3,
                 margin: float = 1e-3) -> None:
        self.model = model
        self.tolerance, self.reach, self.margin = float(tolerance), float(reach), float(margin)
        n = model.n_particles
        self._triangles = np.ascontiguousarray(model.surface_triangles, dtype=np.int64)
        self._topology = surface_topology(self._triangles, n)
        organs = range(len(model.organs))
        self._triangle_range = [model.organ_slice('triangle', o) for o in organs]
        self._surface = [np.unique(self._triangles[r]) for r in self._triangle_range]
        self._movable = [~model.fixed[s] for s in self._surface]
        self._blocked = np.zeros(n, dtype=np.uint8)
        #: how many times the candidate lists were built (the first at construction)
        self.builds = 0
        self._floors: dict[tuple[int, int], np.ndarray] = {}
        rest = np.ascontiguousarray(model.rest_positions, dtype=np.float64)
        self._build(rest)
        depth = _entry_depths(rest, self._entry_particle, self._entry_offsets,
                              self._entry_triangles, self._triangles, *self._topology,
                              self.reach)
        for key, entries in self._pair_entries.items():
            floor = np.zeros(n)
            floor[self._entry_particle[entries]] = np.minimum(depth[entries], 0.0)
            self._floors[key] = floor
        self._entry_floor = self._floor_of_entries()

    def _build(self, x: np.ndarray) -> None:
        """Candidate lists and displacement allowances for positions ``x`` (n, 3)."""
        radius = self.reach + 2.0 * self.margin
        organs = len(self.model.organs)
        allowance = np.full(self.model.n_particles, np.inf)
        boxes = [(x[s].min(axis=0), x[s].max(axis=0)) if len(s) else None
                 for s in self._surface]
        edges = [_longest_edge(x, self._triangles, r.start, r.stop) for r in self._triangle_range]
        lists = {}
        for a in range(organs):
            for b in range(a + 1, organs):
                if boxes[a] is None or boxes[b] is None:
                    continue
                gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(
                    boxes[a][0] - boxes[b][1], boxes[b][0] - boxes[a][1]))))
                if gap > radius:  # neither can come within reach unless it moves that far
                    for o in (a, b):
                        allowance[self._surface[o]] = np.minimum(allowance[self._surface[o]],
                                                                 0.5 * (gap - self.reach))
                    continue
                for mine, other in ((a, b), (b, a)):
                    *lists[mine, other], allowed = _pair_lists(
                        x, self._surface[mine], self._movable[mine], self._surface[other],
                        self._triangles, self._topology[1], self._topology[2], radius,
                        max(edges[a], edges[b]), self.reach, self.margin)
                    surface = self._surface[mine]
                    allowance[surface] = np.minimum(allowance[surface], allowed)
        keys = sorted(lists)
        counts = np.cumsum([0] + [len(lists[k][0]) for k in keys])
        self._pair_entries = {k: np.arange(counts[j], counts[j + 1]) for j, k in enumerate(keys)}
        self._entry_particle = np.concatenate([np.zeros(0, np.int64)]
                                              + [lists[k][0] for k in keys])
        self._entry_triangles = np.concatenate([np.zeros(0, np.int64)]
                                               + [lists[k][2] for k in keys])
        sizes = [np.diff(lists[k][1]) for k in keys]
        self._entry_offsets = np.concatenate([[0], np.cumsum(np.concatenate(
            [np.zeros(0, np.int64)] + sizes))]).astype(np.int64)
        self._watch = np.flatnonzero(np.isfinite(allowance) & ~self.model.fixed)
        self._watch_allowance2 = allowance[self._watch] ** 2
        self._watch_reference = np.ascontiguousarray(x[self._watch])
        self._entry_floor = self._floor_of_entries()
        self.builds += 1

    def _floor_of_entries(self) -> np.ndarray:
        floor = np.zeros(len(self._entry_particle))
        for key, entries in self._pair_entries.items():
            if key in self._floors:
                floor[entries] = self._floors[key][self._entry_particle[entries]]
        return floor

    @property
    def candidates(self) -> int:
        """Number of (particle, other organ) lists in use."""
        return len(self._entry_particle)

    def resolve(self, positions: np.ndarray, velocities: np.ndarray,
                skip: np.ndarray | None = None) -> int:
        """Push particles of one organ that penetrate another organ back to its surface, in
        place; returns how many were moved.

        positions, velocities : (n, 3) float64, C-contiguous, m and m/s; modified in place
        skip : (k,) int, particles not to move (for example those the tool holds this step)
        Particles that do not penetrate are left bit-identical. When a surface particle has
        moved beyond its allowance the candidate lists are rebuilt first (see the class doc).
        """
        for name, array in (('positions', positions), ('velocities', velocities)):
            if (array.dtype != np.float64 or not array.flags.c_contiguous
                    or array.shape != (self.model.n_particles, 3)):
                raise ValueError(f'{name} must be a C-contiguous float64 '
                                 f'({self.model.n_particles}, 3) array')
        if len(self._watch) == 0:
            return 0
        if skip is not None:
            self._blocked[skip] = 1
        try:
            count = self._resolve(positions, velocities)
            if count < 0:
                self._build(positions)
                count = self._resolve(positions, velocities)
            return count
        finally:
            if skip is not None:
                self._blocked[skip] = 0

    def _resolve(self, positions: np.ndarray, velocities: np.ndarray) -> int:
        moved = np.empty(len(self._entry_particle), dtype=np.int64)
        return _resolve(positions, velocities, self._blocked, self._watch,
                        self._watch_reference, self._watch_allowance2, self._entry_particle,
                        self._entry_offsets, self._entry_triangles, self._entry_floor,
                        self._triangles, *self._topology, self.reach, self.tolerance, moved)
