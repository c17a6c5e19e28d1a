"""Collision detection of the simulation loop: tool against tissue, tissue against tissue.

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
from dataclasses import dataclass

import numba
import numpy as np

from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.jit import JIT

from .pose import Pose
from .proximity import closest_on_triangle, signed_closest, surface_topology
from .tools import Tool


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
            Every candidate inside the tool at pose_to is among them, also one that was already
            inside at pose_from (tissue that moved into a still or slowly moving tool since the
            last step): particles touching or inside the tool at pose_from slide on it without
            friction, and one the tool drew back from is projected from its own position,
            however far (a motion shorter than a sub-step projects each to the closest surface
            point at pose_to). A particle the tool meets during the motion is carried on the
            face that met it, so its target is on the side the tool came from, never behind the
            tool (:mod:`.tools`).
        """
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        return self.tool.sweep(positions, self.candidates, pose_from, pose_to, self.skin)


# --- tissue against tissue --------------------------------------------------------------------

@numba.njit(**JIT)
def _longest_edge(x, triangles, start, stop):
    """Longest edge of triangles[start:stop], m."""
    longest = 0.0
    for t in range(start, stop):
        for j in range(3):
            a, b = triangles[t, j], triangles[t, (j + 1) % 3]
            d2 = (x[a, 0] - x[b, 0]) ** 2 + (x[a, 1] - x[b, 1]) ** 2 + (x[a, 2] - x[b, 2]) ** 2
            longest = max(longest, d2)
    return math.sqrt(longest)


@numba.njit(**JIT)
def _grow(a):
    """``a`` copied into an array twice as long."""
    grown = np.empty(2 * a.shape[0], dtype=a.dtype)
    grown[:a.shape[0]] = a
    return grown


@numba.njit(**JIT)
def _grid(x, points, lo, hi, cell):
    """Uniform grid of ``points`` (indices into x) over the box lo..hi, at most 64 cells a side.

    returns : cell size (m, at least ``cell``), dims (3,), start (cells + 1,) and the points
        sorted by cell (counting sort: input order within a cell), so the points of cell c are
        ``sorted[start[c]:start[c + 1]]``
    """
    while True:
        dims = np.empty(3, dtype=np.int64)
        for d in range(3):
            dims[d] = int((hi[d] - lo[d]) / cell) + 1
        if dims.max() <= 64:
            break
        cell *= 2.0
    start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    cell_of = np.empty(points.shape[0], dtype=np.int64)
    for m in range(points.shape[0]):
        p = points[m]
        i = min(dims[0] - 1, max(0, int((x[p, 0] - lo[0]) / cell)))
        j = min(dims[1] - 1, max(0, int((x[p, 1] - lo[1]) / cell)))
        k = min(dims[2] - 1, max(0, int((x[p, 2] - lo[2]) / cell)))
        cell_of[m] = i + dims[0] * (j + dims[1] * k)
        start[cell_of[m] + 1] += 1
    for c in range(start.shape[0] - 1):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    ordered = np.empty(points.shape[0], dtype=np.int64)
    for m in range(points.shape[0]):
        ordered[fill[cell_of[m]]] = points[m]
        fill[cell_of[m]] += 1
    return cell, dims, start, ordered


@numba.njit(**JIT)
def _bounds(x, points):
    lo = np.full(3, math.inf)
    hi = np.full(3, -math.inf)
    for p in points:
        for d in range(3):
            lo[d] = min(lo[d], x[p, d])
            hi[d] = max(hi[d], x[p, d])
    return lo, hi


@numba.njit(**JIT)
def _allowances(x, particles, vertices, cell, slack, reach, margin):
    """How far each of ``particles`` may move before the lists against the organ with surface
    ``vertices`` must be rebuilt, m: margin, or half its distance to the other organ less slack
    and reach if that is larger (see :class:`TissueCollision`).

    The distance is bounded below by the largest empty cube of grid cells around the particle
    (counted at once from prefix sums of the cell counts) and by the other's bounding box.
    """
    lo, hi = _bounds(x, vertices)
    cell, dims, start, _ = _grid(x, vertices, lo, hi, cell)
    prefix = np.zeros((dims[2] + 1, dims[1] + 1, dims[0] + 1), dtype=np.int64)
    for k in range(dims[2]):
        for j in range(dims[1]):
            for i in range(dims[0]):
                c = i + dims[0] * (j + dims[1] * k)
                prefix[k + 1, j + 1, i + 1] = (
                    start[c + 1] - start[c] + prefix[k, j + 1, i + 1] + prefix[k + 1, j, i + 1]
                    + prefix[k + 1, j + 1, i] - prefix[k, j, i + 1] - prefix[k, j + 1, i]
                    - prefix[k + 1, j, i] + prefix[k, j, i])
    allowance = np.empty(particles.shape[0])
    for m in range(particles.shape[0]):
        p = particles[m]
        px, py, pz = x[p, 0], x[p, 1], x[p, 2]
        ci = int(math.floor((px - lo[0]) / cell))
        cj = int(math.floor((py - lo[1]) / cell))
        ck = int(math.floor((pz - lo[2]) / cell))
        empty = -1  # the cube of cells within ``empty`` of p's cell holds no vertex
        full = max(dims[0], dims[1], dims[2]) + max(abs(ci), abs(cj), abs(ck)) + 1
        while full - empty > 1:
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
        box = math.sqrt(max(0.0, lo[0] - px, px - hi[0]) ** 2
                        + max(0.0, lo[1] - py, py - hi[1]) ** 2
                        + max(0.0, lo[2] - pz, pz - hi[2]) ** 2)
        gap = max(max(empty, 0) * cell, box)
        allowance[m] = max(margin, 0.5 * (gap - slack - reach))
    return allowance


@numba.njit(**JIT)
def _pair_lists(x, particles, triangles, first, stop, radius):
    """For each of ``particles`` (ascending), the triangles of triangles[first:stop] within
    ``radius`` of it: entry particles (e,) int, CSR offsets (e + 1,) int, triangles (m,) int."""
    empty = (np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64))
    # only particles within radius of the other organ's bounding box can be near its triangles
    other_lo, other_hi = _bounds(x, triangles[first:stop].ravel())
    keep = np.zeros(particles.shape[0], dtype=np.bool_)
    for m in range(particles.shape[0]):
        p = particles[m]
        keep[m] = True
        for d in range(3):
            if x[p, d] < other_lo[d] - radius or x[p, d] > other_hi[d] + radius:
                keep[m] = False
    particles = particles[keep]
    if particles.shape[0] == 0:
        return empty
    lo, hi = _bounds(x, particles)
    cell, dims, start, ordered = _grid(x, particles, lo, hi, 2.0 * radius)
    slot = np.empty(x.shape[0], dtype=np.int64)  # particle -> its position in ``particles``
    for m in range(particles.shape[0]):
        slot[particles[m]] = m
    pair_particle = np.empty(4096, dtype=np.int64)
    pair_triangle = np.empty(4096, dtype=np.int64)
    pairs = 0
    r2 = radius * radius
    cells = np.empty((3, 2), dtype=np.int64)
    for t in range(first, stop):
        a, b, c = triangles[t, 0], triangles[t, 1], triangles[t, 2]
        outside = False
        for d in range(3):
            low = min(x[a, d], x[b, d], x[c, d]) - radius
            high = max(x[a, d], x[b, d], x[c, d]) + radius
            if high < lo[d] or low > hi[d]:
                outside = True
                break
            cells[d, 0] = max(0, int((low - lo[d]) / cell))
            cells[d, 1] = min(dims[d] - 1, int((high - lo[d]) / cell))
        if outside:
            continue
        # cheap rejections: the triangle's bounding sphere, and its plane
        ox, oy, oz = ((x[a, 0] + x[b, 0] + x[c, 0]) / 3.0, (x[a, 1] + x[b, 1] + x[c, 1]) / 3.0,
                      (x[a, 2] + x[b, 2] + x[c, 2]) / 3.0)
        spread = 0.0
        for v in (a, b, c):
            spread = max(spread, (x[v, 0] - ox) ** 2 + (x[v, 1] - oy) ** 2 + (x[v, 2] - oz) ** 2)
        reach2 = (radius + math.sqrt(spread)) ** 2
        ux, uy, uz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        wx, wy, wz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm > 0.0:
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        for k in range(cells[2, 0], cells[2, 1] + 1):
            for j in range(cells[1, 0], cells[1, 1] + 1):
                for i in range(cells[0, 0], cells[0, 1] + 1):
                    g = i + dims[0] * (j + dims[1] * k)
                    for m in range(start[g], start[g + 1]):
                        p = ordered[m]
                        dx, dy, dz = x[p, 0] - ox, x[p, 1] - oy, x[p, 2] - oz
                        if (dx * dx + dy * dy + dz * dz > reach2
                                or abs(dx * nx + dy * ny + dz * nz) > radius):
                            continue
                        qx, qy, qz, _ = closest_on_triangle(
                            x[p, 0], x[p, 1], x[p, 2], x[a, 0], x[a, 1], x[a, 2],
                            x[b, 0], x[b, 1], x[b, 2], x[c, 0], x[c, 1], x[c, 2])
                        if (x[p, 0] - qx) ** 2 + (x[p, 1] - qy) ** 2 + (x[p, 2] - qz) ** 2 > r2:
                            continue
                        if pairs == pair_particle.shape[0]:
                            pair_particle = _grow(pair_particle)
                            pair_triangle = _grow(pair_triangle)
                        pair_particle[pairs] = slot[p]
                        pair_triangle[pairs] = t
                        pairs += 1
    if pairs == 0:
        return empty
    counts = np.zeros(particles.shape[0] + 1, dtype=np.int64)
    for q in range(pairs):
        counts[pair_particle[q] + 1] += 1
    for m in range(particles.shape[0]):
        counts[m + 1] += counts[m]
    fill = counts[:-1].copy()
    listed = np.empty(pairs, dtype=np.int64)
    for q in range(pairs):  # by particle, triangles ascending within each list
        listed[fill[pair_particle[q]]] = pair_triangle[q]
        fill[pair_particle[q]] += 1
    entries = 0
    for m in range(particles.shape[0]):
        entries += counts[m + 1] > counts[m]
    entry_particle = np.empty(entries, dtype=np.int64)
    offsets = np.zeros(entries + 1, dtype=np.int64)
    e = 0
    for m in range(particles.shape[0]):
        if counts[m + 1] > counts[m]:
            entry_particle[e] = particles[m]
            offsets[e + 1] = counts[m + 1]
            e += 1
    return entry_particle, offsets, listed


@numba.njit(inline='always', **JIT)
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


@numba.njit(**JIT)
def _entry_depths(x, entry_particle, entry_offsets, entry_triangles, triangles, neighbours,
                  vertex_offsets, vertex_triangles):
    """Signed distance of each entry's particle to the other organ's surface, m (exact: the
    list holds every triangle within the list radius, and each list holds one)."""
    depth = np.empty(entry_particle.shape[0])
    for e in range(entry_particle.shape[0]):
        i = entry_particle[e]
        _, t = _closest_in_list(x, i, entry_triangles, entry_offsets[e], entry_offsets[e + 1],
                                triangles)
        depth[e] = signed_closest(x[i, 0], x[i, 1], x[i, 2], x, triangles, neighbours,
                                  vertex_offsets, vertex_triangles, t)[0]
    return depth


@numba.njit(**JIT)
def _resolve(x, v, blocked, pair_shift, pair_near_moved, shift_offsets, shift_watch, watch,
             watch_reference, watch_pair, watch_side, watch_allowance2, watch_near,
             entry_particle, entry_watch, entry_offsets, entry_triangles, entry_floor,
             entry_clearance, triangles, neighbours, vertex_offsets, vertex_triangles, reach,
             tolerance, moved):
    """Push penetrating particles out, in place (Gauss-Seidel: entries in order).

    blocked : (n,) uint8, 1 for particles not to move; used as scratch, restored on return
    pair_shift (pairs, 3), pair_near_moved (pairs, 2) : scratch, the mean motion of each pair's
        near particles and the largest motion relative to it of one of them on each side
    watch_* : (w,) per watched (particle, pair): reference position at the pair's build, pair,
        side (0: the pair's first organ, 1: its second), squared allowance, near flag;
        shift_watch : CSR by pair of the watch rows of its near particles; entry_watch : (e,)
        the watch row of each entry's particle
    returns : the number of distinct particles moved (listed in moved[:count]), or -1 - s
        (nothing changed) if a particle of pair s has moved farther than its allowance,
        relative to the pair's mean motion, since the pair's lists were built
    """
    for s in range(pair_shift.shape[0]):
        pair_shift[s, :] = 0.0
        pair_near_moved[s, :] = 0.0
        count = shift_offsets[s + 1] - shift_offsets[s]
        for k in range(shift_offsets[s], shift_offsets[s + 1]):
            w = shift_watch[k]
            for d in range(3):
                pair_shift[s, d] += x[watch[w], d] - watch_reference[w, d]
        if count > 0:
            for d in range(3):
                pair_shift[s, d] /= count
    for k in range(watch.shape[0]):
        i, s = watch[k], watch_pair[k]
        d2 = ((x[i, 0] - watch_reference[k, 0] - pair_shift[s, 0]) ** 2
              + (x[i, 1] - watch_reference[k, 1] - pair_shift[s, 1]) ** 2
              + (x[i, 2] - watch_reference[k, 2] - pair_shift[s, 2]) ** 2)
        if d2 > watch_allowance2[k]:
            return -1 - s
        if watch_near[k]:
            side = watch_side[k]
            pair_near_moved[s, side] = max(pair_near_moved[s, side], math.sqrt(d2))
    count = 0
    for e in range(entry_particle.shape[0]):
        i, w = entry_particle[e], entry_watch[e]
        s = watch_pair[w]
        if blocked[i] == 1:
            continue
        # outside at the build by more than it and the other organ's nearby triangles can have
        # moved relative to each other since: it cannot have crossed into it
        moved_here = math.sqrt((x[i, 0] - watch_reference[w, 0] - pair_shift[s, 0]) ** 2
                               + (x[i, 1] - watch_reference[w, 1] - pair_shift[s, 1]) ** 2
                               + (x[i, 2] - watch_reference[w, 2] - pair_shift[s, 2]) ** 2)
        if entry_clearance[e] > moved_here + pair_near_moved[s, 1 - watch_side[w]]:
            continue
        d2, t = _closest_in_list(x, i, entry_triangles, entry_offsets[e], entry_offsets[e + 1],
                                 triangles)
        floor = entry_floor[e]
        if d2 > reach * reach or (floor == 0.0 and d2 <= tolerance * tolerance):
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
    distinct = 0  # a particle pushed out of two organs counts once; moved[:distinct] lists them
    for k in range(count):
        i = moved[k]
        if blocked[i] == 0:
            blocked[i] = 2
            moved[distinct] = i
            distinct += 1
    for k in range(distinct):
        blocked[moved[k]] = 0
    return distinct


@dataclass
class _Pair:
    """Candidate lists and watch of one pair of organs (a < b), built at positions ``reference``.

    watch : (w,) particles watched (both organs' surfaces); allowance (w,) m; near (w,) bool
    lists : for (a, b) and (b, a): entry particles, CSR offsets, triangles (see _pair_lists)
    clearance : for (a, b) and (b, a): signed distance of each entry at the build, m
    """

    organs: tuple[int, int]
    watch: np.ndarray
    reference: np.ndarray
    allowance: np.ndarray
    near: np.ndarray
    lists: dict
    clearance: dict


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
        reach + 2 margin of it. A pair's lists hold until one of its surface particles has moved,
        relative to the mean motion of the pair's particles near each other (two organs that
        sag or are pushed together keep their lists), farther than its allowance: margin near
        the other organ, about half its distance to it farther away; then that pair's lists are
        rebuilt (about 1-2 ms for the liver and gallbladder of the default scene). A particle
        that was outside the other organ at the build is skipped while its clearance then
        exceeds its own relative motion plus the largest relative motion of the other organ's
        particles near it. Organs far apart are only watched for approaching (absolute motion
        against half their gap); a one-organ model costs nothing.
    """

    def __init__(self, model: TissueModel, tolerance: float = 1e-4, reach: float = 2e-3,
                 margin: float = 1e-3) -> None:
        self.model = model
        self.tolerance, self.reach, self.margin = float(tolerance), float(reach), float(margin)
        n = model.n_particles
        self._triangles = np.ascontiguousarray(model.surface_triangles, dtype=np.int64)
        self._topology = surface_topology(self._triangles, n)
        organs = len(model.organs)
        self._triangle_range = [model.organ_slice('triangle', o) for o in range(organs)]
        self._surface = [np.unique(self._triangles[r]) for r in self._triangle_range]
        self._movable = [s[~model.fixed[s]] for s in self._surface]
        self._blocked = np.zeros(n, dtype=np.uint8)
        #: how many times the lists of a pair of organs were built (one per pair at construction)
        self.builds = 0
        rest = np.ascontiguousarray(model.rest_positions, dtype=np.float64)
        self._pairs = [self._build_pair(rest, a, b) for a in range(organs)
                       for b in range(a + 1, organs) if len(self._surface[a])
                       and len(self._surface[b])]
        # rest overlaps: the depth each particle may keep
        self._floors: dict[tuple[int, int], np.ndarray] = {}
        for pair in self._pairs:
            for key, (particles, _, _) in pair.lists.items():
                depth = pair.clearance[key]
                floor = np.zeros(n)
                floor[particles] = np.where(np.abs(depth) <= self.reach, np.minimum(depth, 0.0),
                                            0.0)
                self._floors[key] = floor
        self._assemble()

    def _build_pair(self, x: np.ndarray, a: int, b: int) -> _Pair:
        """Lists and allowances of the pair (a, b) for positions ``x`` (n, 3)."""
        self.builds += 1
        radius = self.reach + 2.0 * self.margin
        watch = np.concatenate([self._surface[a], self._surface[b]])
        lo_a, hi_a = x[self._surface[a]].min(axis=0), x[self._surface[a]].max(axis=0)
        lo_b, hi_b = x[self._surface[b]].min(axis=0), x[self._surface[b]].max(axis=0)
        gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a))))
        if gap > radius:  # neither can come within reach unless it moves that far
            return _Pair((a, b), watch, x[watch], np.full(len(watch), 0.5 * (gap - self.reach)),
                         np.zeros(len(watch), bool), {}, {})
        slack = max(_longest_edge(x, self._triangles, r.start, r.stop)
                    for r in (self._triangle_range[a], self._triangle_range[b]))
        allowance = np.concatenate([
            _allowances(x, self._surface[mine], self._surface[other], radius + slack, slack,
                        self.reach, self.margin) for mine, other in ((a, b), (b, a))])
        lists, clearance = {}, {}
        for mine, other in ((a, b), (b, a)):
            rows = self._triangle_range[other]
            lists[mine, other] = _pair_lists(x, self._movable[mine], self._triangles, rows.start,
                                             rows.stop, radius)
            clearance[mine, other] = _entry_depths(x, *lists[mine, other], self._triangles,
                                                   *self._topology)
        return _Pair((a, b), watch, x[watch], allowance, allowance <= self.margin, lists,
                     clearance)

    def _assemble(self) -> None:
        """The flat arrays of the kernel from the pairs (entries in organ order: (a, b) lists
        before (b, a) for a < b, pairs in order)."""

        def cat(arrays: list, dtype: type) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate([np.zeros(0, dtype)] + list(arrays)),
                                        dtype=dtype)

        pairs = self._pairs
        self._watch = cat([p.watch for p in pairs], np.int64)
        self._watch_reference = np.ascontiguousarray(
            np.concatenate([np.zeros((0, 3))] + [p.reference for p in pairs]))
        self._watch_pair = cat([np.full(len(p.watch), s) for s, p in enumerate(pairs)], np.int64)
        self._watch_side = cat([np.repeat([0, 1], [len(self._surface[p.organs[0]]),
                                                   len(self._surface[p.organs[1]])])
                                for p in pairs], np.int64)
        self._watch_allowance2 = cat([p.allowance for p in pairs], np.float64) ** 2
        self._watch_near = cat([p.near for p in pairs], np.bool_)
        starts = np.cumsum([0] + [len(p.watch) for p in pairs])
        self._shift_watch = cat([start + np.flatnonzero(p.near)
                                 for start, p in zip(starts, pairs)], np.int64)
        self._shift_offsets = np.concatenate([[0], np.cumsum([p.near.sum() for p in pairs])]
                                             ).astype(np.int64)
        particle, watch_row, offsets, triangles, floor, clearance = [], [], [], [], [], []
        for start, p in zip(starts, pairs):
            for key in sorted(p.lists):
                entries, csr, listed = p.lists[key]
                particle.append(entries)
                # the watch rows are organ a's then organ b's surface: ascending particles
                watch_row.append(start + np.searchsorted(p.watch, entries))
                offsets.append(np.diff(csr))
                triangles.append(listed)
                floor.append(self._floors[key][entries] if key in self._floors
                             else np.zeros(len(entries)))
                clearance.append(p.clearance[key])
        self._entry_particle = cat(particle, np.int64)
        self._entry_watch = cat(watch_row, np.int64)
        self._entry_offsets = np.concatenate([[0], np.cumsum(cat(offsets, np.int64))]).astype(
            np.int64)
        self._entry_triangles = cat(triangles, np.int64)
        self._entry_floor = cat(floor, np.float64)
        self._entry_clearance = cat(clearance, np.float64)
        self._pair_shift = np.zeros((len(pairs), 3))
        self._pair_near_moved = np.zeros((len(pairs), 2))
        self._moved = np.empty(len(self._entry_particle), dtype=np.int64)     # kernel scratch
        self._count = 0

    @property
    def moved(self) -> np.ndarray:
        """(m,) int: the particles that the last :meth:`resolve` moved (a view: copy to keep)."""
        return self._moved[:self._count]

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
        Particles that do not penetrate are left bit-identical. The lists of a pair whose
        particles have moved beyond their allowance are rebuilt first (see the class doc).
        """
        for name, array in (('positions', positions), ('velocities', velocities)):
            if (array.dtype != np.float64 or not array.flags.c_contiguous
                    or array.shape != (self.model.n_particles, 3)):
                raise ValueError(f'{name} must be a C-contiguous float64 '
                                 f'({self.model.n_particles}, 3) array')
        self._count = 0
        if len(self._watch) == 0:
            return 0
        if skip is not None:
            self._blocked[skip] = 1
        try:
            for _ in range(len(self._pairs) + 1):
                count = self._resolve(positions, velocities)
                if count >= 0:
                    self._count = count
                    return count
                stale = -1 - count
                self._pairs[stale] = self._build_pair(positions, *self._pairs[stale].organs)
                self._assemble()
            raise AssertionError('every pair was rebuilt, yet one is still stale')
        finally:
            if skip is not None:
                self._blocked[skip] = 0

    def _resolve(self, positions: np.ndarray, velocities: np.ndarray) -> int:
        return _resolve(positions, velocities, self._blocked, self._pair_shift,
                        self._pair_near_moved, self._shift_offsets, self._shift_watch,
                        self._watch, self._watch_reference, self._watch_pair,
                        self._watch_side, self._watch_allowance2, self._watch_near,
                        self._entry_particle, self._entry_watch, self._entry_offsets,
                        self._entry_triangles, self._entry_floor, self._entry_clearance,
                        self._triangles, *self._topology, self.reach, self.tolerance,
                        self._moved)
