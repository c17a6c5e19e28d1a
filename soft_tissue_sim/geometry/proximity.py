"""Closest points on, and signed distances to, closed triangle surfaces (numba kernels).

The sign comes from angle-weighted pseudo-normals (Baerentzen and Aanaes 2005, "Signed distance
computation using the angle weighted pseudonormal"): for a closed, consistently outward-wound
surface and a point p whose closest surface point is c, the distance is negative (p inside) exactly
when (p - c) . n < 0, where n is the pseudo-normal of the feature that holds c: the face normal, the
sum of the two face normals of an edge, or the sum of the face normals around a vertex weighted by
the face angles at the vertex. This works for any closed surface, convex or not.

Used for the tool mesh (:class:`~.tools.MeshTool`, whose closest triangle comes from python-fcl)
and for tissue-tissue contact (:class:`~.collision.TissueCollision`, on the deformed organ
surfaces). Every kernel is plain sequential code, so the same inputs give bit-identical outputs.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from soft_tissue_sim.jit import JIT

#: Where on a triangle (a, b, c) its closest point lies: the face, an edge, or a vertex. Edge j of
#: a triangle runs from its vertex j to vertex (j + 1) % 3.
FACE, EDGE_AB, EDGE_BC, EDGE_CA, VERTEX_A, VERTEX_B, VERTEX_C = range(7)


def surface_topology(triangles: np.ndarray, n_vertices: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjacency that the pseudo-normals need.

    triangles : (t, 3) int, vertex indices, consistently wound
    n_vertices : number of vertices (indices run below it)
    returns : neighbours (t, 3) int, the triangle across edge j of each triangle (-1 where the
        edge is open or shared by more than two triangles: its pseudo-normal is then the face
        normal); vertex_offsets (n_vertices + 1,) int and vertex_triangles (3 t,) int, the
        triangles around each vertex in CSR form (those of vertex v are
        ``vertex_triangles[vertex_offsets[v]:vertex_offsets[v + 1]]``, ascending)
    """
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    t = len(triangles)
    if t == 0:
        return (np.zeros((0, 3), np.int64), np.zeros(n_vertices + 1, np.int64),
                np.zeros(0, np.int64))
    start = triangles.reshape(-1)
    end = triangles[:, [1, 2, 0]].reshape(-1)
    keys, counts = np.unique(start * n_vertices + end, return_counts=True)
    # the directed edge (a, b) of a triangle meets its neighbour's (b, a); an edge is manifold when
    # each of the two occurs exactly once
    own = np.searchsorted(keys, start * n_vertices + end)
    reverse = end * n_vertices + start
    other = np.minimum(np.searchsorted(keys, reverse), len(keys) - 1)
    manifold = (keys[other] == reverse) & (counts[own] == 1) & (counts[other] == 1)
    edge_owner = np.empty(len(keys), dtype=np.int64)
    edge_owner[own] = np.arange(3 * t) // 3
    neighbours = np.where(manifold, edge_owner[other], -1)
    flat = triangles.reshape(-1)
    vertex_triangles = np.argsort(flat, kind='stable') // 3
    vertex_offsets = np.zeros(n_vertices + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=n_vertices), out=vertex_offsets[1:])
    return neighbours.reshape(t, 3), vertex_offsets, vertex_triangles.astype(np.int64)


@numba.njit(inline='always', **JIT)
def closest_on_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest point of triangle (a, b, c) to p (Ericson, Real-Time Collision Detection, 5.1.5).

    All arguments are float coordinates; returns (qx, qy, qz, region) with region one of FACE,
    EDGE_AB, EDGE_BC, EDGE_CA, VERTEX_A, VERTEX_B, VERTEX_C.
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, VERTEX_A
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz, VERTEX_B
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, EDGE_AB
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz, VERTEX_C
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, EDGE_CA
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz), EDGE_BC
    total = va + vb + vc
    if total <= 0.0:  # degenerate (zero-area) triangle: its first vertex stands for it
        return ax, ay, az, VERTEX_A
    v = vb / total
    w = vc / total
    return (ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, FACE)


@numba.njit(inline='always', **JIT)
def _angle(y, x):
    """atan2(y, x) for y >= 0, in [0, pi], by a minimax polynomial (error below 1e-5 rad): the
    library call was most of the cost of a vertex pseudo-normal."""
    ax = abs(x)
    if ax >= y:
        a = y / ax if ax > 0.0 else 0.0
    else:
        a = ax / y
    s = a * a
    r = a * (0.99997726 + s * (-0.33262347 + s * (0.19354346 + s * (-0.11643287
                                                                      + s * (0.05265332
                                                                             - s * 0.01172120)))))
    if y > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    return r


@numba.njit(inline='always', **JIT)
def _face_normal(x, triangles, t):
    """Unit normal (right-hand rule on the winding) of triangle t; zero for a degenerate one."""
    a, b, c = triangles[t, 0], triangles[t, 1], triangles[t, 2]
    ux, uy, uz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
    vx, vy, vz = x[c, 0] - x[a, 0], x[c, 1] - x[a, 1], x[c, 2] - x[a, 2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if norm == 0.0:
        return 0.0, 0.0, 0.0
    return nx / norm, ny / norm, nz / norm


@numba.njit(inline='always', **JIT)
def _vertex_pseudo_normal(x, triangles, vertex_offsets, vertex_triangles, v):
    """Sum of the unit face normals around vertex v weighted by their angles at v."""
    sx = sy = sz = 0.0
    for k in range(vertex_offsets[v], vertex_offsets[v + 1]):
        t = vertex_triangles[k]
        if triangles[t, 0] == v:
            b, c = triangles[t, 1], triangles[t, 2]
        elif triangles[t, 1] == v:
            b, c = triangles[t, 2], triangles[t, 0]
        else:
            b, c = triangles[t, 0], triangles[t, 1]
        ux, uy, uz = x[b, 0] - x[v, 0], x[b, 1] - x[v, 1], x[b, 2] - x[v, 2]
        vx, vy, vz = x[c, 0] - x[v, 0], x[c, 1] - x[v, 1], x[c, 2] - x[v, 2]
        cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        cross = math.sqrt(cx * cx + cy * cy + cz * cz)
        if cross == 0.0:
            continue
        weight = _angle(cross, ux * vx + uy * vy + uz * vz) / cross
        sx += weight * cx
        sy += weight * cy
        sz += weight * cz
    return sx, sy, sz


@numba.njit(**JIT)
def _vertex_normals(x, triangles, vertex_offsets, vertex_triangles, out):
    for v in range(len(out)):
        sx, sy, sz = _vertex_pseudo_normal(x, triangles, vertex_offsets, vertex_triangles, v)
        norm = math.sqrt(sx * sx + sy * sy + sz * sz)
        if norm > 0.0:
            out[v, 0], out[v, 1], out[v, 2] = sx / norm, sy / norm, sz / norm


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit outward normals (n, 3) of the vertices of a consistently outward-wound surface: the
    angle-weighted pseudo-normals; zero for a vertex of no triangle (or only degenerate ones).

    positions : (n, 3) float, m; triangles : (t, 3) int
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    _, vertex_offsets, vertex_triangles = surface_topology(triangles, len(positions))
    out = np.zeros((len(positions), 3))
    _vertex_normals(positions, triangles, vertex_offsets, vertex_triangles, out)
    return out


@numba.njit(inline='always', **JIT)
def feature_normal(x, triangles, neighbours, vertex_offsets, vertex_triangles, t, region):
    """Pseudo-normal (not normalised) of the feature ``region`` of triangle t."""
    if region == FACE:
        return _face_normal(x, triangles, t)
    if region <= EDGE_CA:
        ax, ay, az = _face_normal(x, triangles, t)
        other = neighbours[t, region - EDGE_AB]
        if other < 0:
            return ax, ay, az
        bx, by, bz = _face_normal(x, triangles, other)
        return ax + bx, ay + by, az + bz
    return _vertex_pseudo_normal(x, triangles, vertex_offsets, vertex_triangles,
                                 triangles[t, region - VERTEX_A])


@numba.njit(inline='always', **JIT)
def signed_closest(px, py, pz, x, triangles, neighbours, vertex_offsets, vertex_triangles, t):
    """Signed distance of p to the surface, given that triangle t holds its closest point.

    x : (n, 3) float vertex positions; triangles, neighbours, vertex_offsets, vertex_triangles as
    returned by :func:`surface_topology`.
    returns : (sd, qx, qy, qz, nx, ny, nz): sd negative inside; q the closest surface point; n the
        outward unit normal there ((p - q) / |p - q| signed outward, or the normalised
        pseudo-normal when p lies on the surface)
    """
    a, b, c = triangles[t, 0], triangles[t, 1], triangles[t, 2]
    qx, qy, qz, region = closest_on_triangle(
        px, py, pz, x[a, 0], x[a, 1], x[a, 2], x[b, 0], x[b, 1], x[b, 2],
        x[c, 0], x[c, 1], x[c, 2])
    nx, ny, nz = feature_normal(x, triangles, neighbours, vertex_offsets, vertex_triangles, t,
                                region)
    dx, dy, dz = px - qx, py - qy, pz - qz
    distance = math.sqrt(dx * dx + dy * dy + dz * dz)
    sign = 1.0 if dx * nx + dy * ny + dz * nz >= 0.0 else -1.0
    if distance > 0.0:
        s = sign / distance
        return sign * distance, qx, qy, qz, dx * s, dy * s, dz * s
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if norm == 0.0:
        return 0.0, qx, qy, qz, 0.0, 0.0, 0.0
    return 0.0, qx, qy, qz, nx / norm, ny / norm, nz / norm


@numba.njit(**JIT)
def signed_closest_many(points, closest_triangle, x, triangles, neighbours, vertex_offsets,
                        vertex_triangles, sd, surface, normal):
    """:func:`signed_closest` for many points, in place.

    points : (k, 3) float; closest_triangle : (k,) int, triangle holding each point's closest
    surface point; sd (k,), surface (k, 3), normal (k, 3) : float outputs
    """
    for i in range(points.shape[0]):
        d, qx, qy, qz, nx, ny, nz = signed_closest(
            points[i, 0], points[i, 1], points[i, 2], x, triangles, neighbours, vertex_offsets,
            vertex_triangles, closest_triangle[i])
        sd[i] = d
        surface[i, 0], surface[i, 1], surface[i, 2] = qx, qy, qz
        normal[i, 0], normal[i, 1], normal[i, 2] = nx, ny, nz
