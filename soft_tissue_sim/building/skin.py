"""The skin: each soft organ's smooth contact and visual surface, mapped onto its tets.

The skin is a closed, outward-wound triangle surface finer than the boundary of the organ's tet
mesh (docs/model-building.md says where each kind of source gets it). Each skin vertex is bound
to the four particles of one tet by barycentric weights, x_k = sum_j w_kj p_j, as SOFA's
BarycentricMapping binds a collision or visual model to its mechanical mesh (Faure et al., SOFA:
a multi-model framework for interactive physical simulation, 2012): the skin moves with the
particles, and a force f_k on skin vertex k goes back to particle j as w_kj f_k.

The tet of a vertex is the one, among the tets of nearest centroids (:data:`CANDIDATES`), whose
smallest barycentric weight of the vertex is largest: the tet that contains it, or for a vertex
just outside the tet mesh the tet it is least outside of (then one or two weights are slightly
negative, and the weights still reproduce the vertex). The arithmetic is additions,
multiplications and divisions only (no BLAS, no transcendental functions), so the weights have
the same bits on every processor (:mod:`soft_tissue_sim.portable`).
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

#: Tets searched per vertex, by nearest centroid. On the default scene's skins, 256 instead
#: changes the tet of 1 vertex in 24801, and of those outside the tets none comes inside
#: (docs/model-building.md).
CANDIDATES = 32

#: Vertices located at a time.
CHUNK = 4096

#: A vertex whose smallest weight in its tet is below this lies far outside the tet mesh (more
#: than half the tet's height beyond a face): it is moved toward the tet to this weight.
MIN_WEIGHT = -0.5


def _det(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a . (b x c), written out (portable bits). a, b, c : (..., 3); returns (...)."""
    return (a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
            + a[..., 1] * (b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2])
            + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]))


def barycentric(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric weights of points in tets (unclamped: negative outside).

    corners : (..., 4, 3) float, m, the tets' corners (non-degenerate)
    points : (..., 3) float, m
    returns : (..., 4) float, weights summing to 1, with sum_j w_j corners_j = point
    """
    a = corners[..., 0, :]
    e1, e2, e3 = (corners[..., j, :] - a for j in (1, 2, 3))
    d = points - a
    volume = _det(e1, e2, e3)
    w1, w2, w3 = _det(d, e2, e3) / volume, _det(e1, d, e3) / volume, _det(e1, e2, d) / volume
    return np.stack([1.0 - (w1 + w2 + w3), w1, w2, w3], axis=-1)


def interpolate(positions: np.ndarray, particles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Points at the given weights of the given particles, summed in a fixed order.

    positions : (n, 3) float, m; particles : (k, 4) int; weights : (k, 4) float
    returns : (k, 3) float, m
    """
    corners = positions[particles]
    out = weights[:, 0, None] * corners[:, 0]
    for j in (1, 2, 3):
        out = out + weights[:, j, None] * corners[:, j]
    return out


def locate(positions: np.ndarray, tets: np.ndarray, points: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """The tet of each point (see the module) and the point's weights in it.

    positions : (n, 3) float, m; tets : (m, 4) int, positively oriented; points : (k, 3) float, m
    returns : tet index (k,) int; weights (k, 4) float (sum 1, unclamped)
    """
    positions = np.asarray(positions, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    corners = positions[tets]
    centroids = (corners[:, 0] + corners[:, 1] + corners[:, 2] + corners[:, 3]) * 0.25
    count = min(CANDIDATES, len(tets))
    _, candidates = cKDTree(centroids).query(points, k=count)
    candidates = np.sort(np.asarray(candidates, dtype=np.int64).reshape(len(points), count),
                         axis=1)  # ties go to the lowest tet index
    best = np.zeros(len(points), dtype=np.int64)
    weights = np.zeros((len(points), 4))
    for start in range(0, len(points), CHUNK):    # bounds the (chunk, count, 4, 3) temporaries
        block = slice(start, start + CHUNK)
        w = barycentric(corners[candidates[block]], points[block, None, :])
        pick = np.argmax(w.min(axis=2), axis=1)
        rows = np.arange(len(pick))
        best[block], weights[block] = candidates[block][rows, pick], w[rows, pick]
    return best, weights


def attach(positions: np.ndarray, tets: np.ndarray, vertices: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Bind skin vertices to an organ's tets.

    positions : (n, 3) float, m, the organ's particles; tets : (m, 4) int, positively oriented
    vertices : (k, 3) float, m, the skin's rest positions
    returns : particles (k, 4) int (indices into ``positions``), weights (k, 4) float, vertices
        (k, 3) float, m (as given, except those far outside the tet mesh, moved toward their tet
        until their smallest weight is :data:`MIN_WEIGHT`), and a note if any was moved
    """
    tet, weights = locate(positions, tets, vertices)
    particles = np.asarray(tets, dtype=np.int64)[tet]
    vertices = np.array(vertices, dtype=np.float64)
    far = weights.min(axis=1) < MIN_WEIGHT
    if not far.any():
        return particles, weights, vertices, []
    # Along the line from the vertex to its point in the tet (negative weights clamped to 0),
    # the nearest point whose smallest weight is MIN_WEIGHT (weights are affine in position).
    inner = np.maximum(weights[far], 0.0)
    inner /= inner.sum(axis=1, keepdims=True)
    outer = weights[far]
    with np.errstate(divide='ignore', invalid='ignore'):
        reach = np.where(outer < MIN_WEIGHT, (MIN_WEIGHT - inner) / (outer - inner), np.inf)
    weights[far] = inner + reach.min(axis=1, keepdims=True) * (outer - inner)
    moved = interpolate(positions, particles[far], weights[far])
    distance = np.sqrt(((moved - vertices[far]) ** 2).sum(axis=1)).max()
    vertices[far] = moved
    return particles, weights, vertices, [
        f'skin: {int(far.sum())} of {len(vertices)} vertices lay more than half a tet outside '
        f'the tet mesh: moved toward it to half a tet (by up to {distance * 1e3:.2f} mm)']


def subdivided_boundary(positions: np.ndarray, triangles: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The skin of an organ without a finer source surface: its tet boundary, every triangle
    split into four at its edges' midpoints (so it lies on the boundary exactly).

    positions : (n, 3) float, m; triangles : (t, 3) int, the boundary, outward winding
    returns : vertices (v, 3) float, m; triangles (4 t, 3) int, indices into the vertices,
        outward winding
    """
    used, local = np.unique(triangles, return_inverse=True)
    vertices, faces = trimesh.remesh.subdivide(positions[used], local.reshape(-1, 3))
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
