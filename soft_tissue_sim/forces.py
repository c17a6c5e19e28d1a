"""Forces of the mass-spring model (MODEL.md section 3) as numba kernels over flat arrays.

Every spring (i, j) -- the structural springs of each organ and the repulsive springs between
organs alike -- exerts on particle i the force

    F = k (l - l0) d  +  c ((v_j - v_i) . d) d  -  k_b theta b

(structural, damping along the spring only, flexural toward the rest direction d0) and -F on
particle j, so that every term conserves linear momentum; the structural and damping terms are
central and also conserve angular momentum, the flexural term by design does not (it anchors the
orientation to the rest pose). With s = |d x d0| = sin(theta) and b = (d0 - (d . d0) d) / s, the
flexural term is computed as -k_b (theta / s) (d0 - (d . d0) d), which is smooth as theta -> 0
and exactly zero at theta = 0 (MODEL.md's guard). theta = atan2(s, d . d0) uses an inlined
polynomial (error below 2e-9 rad) instead of ``math.atan2``, a scalar library call that keeps the
loop from vectorising (MEASURED.md).

Effective material. A Lloyd spring network represents Poisson's ratio 1/4 only, and its Young's
modulus depends on the mesh: measured in uniaxial compression, 0.87 E (and nu 0.09) on the
regular Kuhn grid of ``creation.block_model``, whose cubes are all split along the same
diagonal (it is anisotropic: pressing straight down gives a sideways force too), 1.25 E on the
mirrored Kuhn grid; sphere indentation of a gmsh Delaunay mesh follows Hertz with E to within
-8%..+29% at 0.1-0.4 R (test/test_hertz.py). The flexural springs stiffen the tissue: measured in
that indentation, beta = 0.05 raises the force 1.21x, beta = 0.1 1.38x, beta = 1 3.6x over
beta = 0, so a material with bending on has an indentation modulus of about E (1 + 4 beta) for
beta up to 0.1 (the default scene's beta = 0.05: 1.2 E), 3.6 E at beta = 1.

A repulsive (interface) spring that is ``attached`` acts as above, both ways. One that is
contact-only acts only while compressed, and **(choice, refining MODEL.md)** its structural and
damping terms act along its rest direction d0 -- the contact normal of the two organs at rest --
with the compression measured along it, s = (x_j - x_i) . d0 < l0:

    F = k (s - l0) d0  +  c ((v_j - v_i) . d0) d0  -  k_b theta b

A compressed spring that pushed along its current direction d would be laterally unstable (its
geometric stiffness k (1 - l0 / l) across d is negative): measured on a gallbladder-like block
resting on a liver-like block, it slid off sideways within 40 ms, and particles that crossed over
(s < 0, l > l0) were released into the other organ. Along d0 the spring only ever pushes the
organs apart, keeps pushing until a particle is back on its own side, and lets them slide
(frictionless) over each other. While s >= l0 all three of its terms are zero (a contact that is
not touching transmits neither damping nor bending force, otherwise the organs would be glued
together). A contact-only spring of zero rest length (organs meshed touching) has no d0 and never
acts; the tissue-against-tissue push-out of :mod:`.collision` covers such interfaces.

Gravity m_i g is the one external force.

The kernels run on one thread in a fixed order, in three passes over flat contiguous arrays
(MEASURED.md): the relative positions (and velocities) of every spring's ends, gathered into
(3, S) arrays; the per-spring arithmetic, vectorised by LLVM (``error_model='numpy'``, no more
than four output rows: measured, a fused gather-and-compute loop or more output rows stopped
the vectorisation and ran 2.5x slower); and a per-particle gather over a CSR list of each
particle's springs. Every sum is taken in the same order on every run, so results are
bit-identical (no scatter with atomics, no parallel reduction). Measured on a 5k-particle block
with 30.7k springs, one thread: 0.35-0.45 ms for the whole pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .model import TissueModel

_JIT = dict(cache=True, error_model='numpy', nogil=True)

#: Coefficients of atan(t) / t as a polynomial in t^2 on t in [0, 1] (Chebyshev fit, degree 10).
_ATAN = (0.9999999997078677, -0.33333325679639003, 0.19999667044833774, -0.14280018685180398,
         0.11060466261920841, -0.0882243022823985, 0.06772960571778729, -0.04519964503916597,
         0.023025542330331647, -0.007569204628910682, 0.001168279427077743)
_A0, _A1, _A2, _A3, _A4, _A5, _A6, _A7, _A8, _A9, _A10 = _ATAN


@numba.njit(inline='always', **_JIT)
def _atan2_positive(y: float, x: float) -> float:
    """atan2(y, x) for y >= 0, branch-free (selects), |error| < 2e-9 rad."""
    ax = abs(x)
    big = max(ax, y)
    small = min(ax, y)
    t = small / big if big > 0.0 else 0.0
    u = t * t
    p = _A10
    p = p * u + _A9
    p = p * u + _A8
    p = p * u + _A7
    p = p * u + _A6
    p = p * u + _A5
    p = p * u + _A4
    p = p * u + _A3
    p = p * u + _A2
    p = p * u + _A1
    p = p * u + _A0
    a = t * p
    a = 0.5 * np.pi - a if y > ax else a
    return np.pi - a if x < 0.0 else a


@dataclass(eq=False)
class SpringNetwork:
    """The springs of a model as flat arrays for the kernels: the structural springs of every
    organ first (in model order), then the interface springs.

    Spring arrays have S = s + p entries; per-spring vectors are stored by component, (3, S), so
    that the arithmetic pass reads contiguous rows. The CSR arrays list, for each particle p, the
    springs it belongs to: ``adjacency_spring[adjacency_start[p]:adjacency_middle[p]]`` those
    whose first particle it is (the spring force F acts on it), then up to
    ``adjacency_start[p + 1]`` those whose second particle it is (-F acts on it), each part in
    increasing spring order.

    first, second : (S,) int32, particles i and j
    stiffness : (S,) float, N/m; damping : (S,) float, N s/m; bending : (S,) float, N/rad
    rest_length : (S,) float, m; rest_direction : (3, S) float, unit d0 (zero where l0 = 0)
    one_sided : (S,) bool, True for contact-only interface springs (they act along d0, and only
        while compressed along it)
    adjacency_start : (n + 1,) int64; adjacency_middle : (n,) int64; adjacency_spring : (2 S,) int32
    """

    first: np.ndarray
    second: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    bending: np.ndarray
    rest_length: np.ndarray
    rest_direction: np.ndarray
    one_sided: np.ndarray
    adjacency_start: np.ndarray
    adjacency_middle: np.ndarray
    adjacency_spring: np.ndarray

    @property
    def n_springs(self) -> int:
        return len(self.first)

    @property
    def n_particles(self) -> int:
        return len(self.adjacency_start) - 1


def spring_network(model: TissueModel) -> SpringNetwork:
    """Flatten the structural and interface springs of ``model`` for the kernels."""
    pairs = np.concatenate([model.springs, model.interface_pairs]).astype(np.int64)
    x = model.rest_positions
    rest = x[pairs[:, 1]] - x[pairs[:, 0]]
    length = np.linalg.norm(rest, axis=1)
    direction = np.divide(rest, length[:, None], out=np.zeros_like(rest),
                          where=length[:, None] > 0)
    one_sided = np.concatenate([np.zeros(len(model.springs), bool), ~model.interface_attached])
    n, count = model.n_particles, len(pairs)
    # sort key: particle, then first (0) / second (1) role, then spring index
    role = np.repeat([0, 1], count)
    ends = pairs.T.ravel()
    order = np.lexsort((np.tile(np.arange(count), 2), role, ends))
    as_first = np.bincount(pairs[:, 0], minlength=n)
    start = np.concatenate([[0], np.cumsum(np.bincount(ends, minlength=n))])
    c = np.ascontiguousarray
    return SpringNetwork(
        first=c(pairs[:, 0], np.int32), second=c(pairs[:, 1], np.int32),
        stiffness=c(np.concatenate([model.spring_stiffness, model.interface_stiffness])),
        damping=c(np.concatenate([model.spring_damping, model.interface_damping])),
        bending=c(np.concatenate([model.spring_bending, model.interface_bending])),
        rest_length=c(length), rest_direction=c(direction.T), one_sided=c(one_sided),
        adjacency_start=c(start, np.int64), adjacency_middle=c(start[:-1] + as_first, np.int64),
        adjacency_spring=c(np.tile(np.arange(count), 2)[order], np.int32))


@numba.njit(**_JIT)
def spring_differences(a, first, second, out):
    """out[:, e] = a[second[e]] - a[first[e]] for every spring e.

    a : (n, 3) float; first, second : (S,) int; out : (3, S) float
    """
    for e in range(len(first)):
        i = first[e]
        j = second[e]
        out[0, e] = a[j, 0] - a[i, 0]
        out[1, e] = a[j, 1] - a[i, 1]
        out[2, e] = a[j, 2] - a[i, 2]


@numba.njit(**_JIT)
def gather_springs(start, middle, spring, per_spring, out):
    """out[p] = sum of per_spring[:, e] over the springs e whose first particle is p, minus the
    sum over those whose second particle is p, in CSR order.

    per_spring : (3, S) float; out : (n, 3) float
    """
    for p in range(len(start) - 1):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for q in range(start[p], middle[p]):
            e = spring[q]
            a0 += per_spring[0, e]
            a1 += per_spring[1, e]
            a2 += per_spring[2, e]
        for q in range(middle[p], start[p + 1]):
            e = spring[q]
            a0 -= per_spring[0, e]
            a1 -= per_spring[1, e]
            a2 -= per_spring[2, e]
        out[p, 0] = a0
        out[p, 1] = a1
        out[p, 2] = a2


@numba.njit(inline='always', **_JIT)
def spring_jacobian(rx, ry, rz, k, kb, l0, d0x, d0y, d0z, one_sided, on, definite):
    """Force derivative of one spring, dF/dr = along u u^T + across (I - u u^T), from
    r = x_j - x_i: returns (ux, uy, uz, along, across), N/m. u is the direction of the
    structural and damping terms (d, or d0 for a contact-only spring). The across term is the
    geometric stiffness k (1 - l0 / l) of the structural term plus the flexural term linearised
    as k_b / l. With ``definite`` the geometric term of a compressed spring (negative) is
    dropped: the positive semidefinite approximation of Baraff and Witkin (1998). ``on`` is 1.0
    for an active spring, 0.0 for an inactive contact-only one."""
    length = np.sqrt(rx * rx + ry * ry + rz * rz)
    inv = 1.0 / length if length > 0.0 else 0.0
    stretch = 0.0 if one_sided else 1.0 - l0 * inv
    if definite and stretch < 0.0:
        stretch = 0.0
    across = (k * stretch + kb * inv) * on
    if one_sided:
        return d0x, d0y, d0z, k * on, across
    return rx * inv, ry * inv, rz * inv, k * on, across


@numba.njit(inline='always', **_JIT)
def spring_force(rx, ry, rz, wx, wy, wz, k, c, kb, l0, d0x, d0y, d0z, one_sided, damping):
    """The force of one spring on its first particle i, from r = x_j - x_i and w = v_j - v_i:
    returns (fx, fy, fz, on), N, with the damping term times ``damping`` (1.0 or 0.0) and ``on``
    1.0 if the spring acts, 0.0 if it is a contact-only spring that is not compressed."""
    length = np.sqrt(rx * rx + ry * ry + rz * rz)
    inv = 1.0 / length if length > 0.0 else 0.0
    dx = rx * inv
    dy = ry * inv
    dz = rz * inv
    separation = rx * d0x + ry * d0y + rz * d0z
    on = 0.0 if (one_sided and separation >= l0) else 1.0
    # direction and extension of the structural and damping terms
    ux = d0x if one_sided else dx
    uy = d0y if one_sided else dy
    uz = d0z if one_sided else dz
    extension = (separation if one_sided else length) - l0
    vu = wx * ux + wy * uy + wz * uz
    cos = dx * d0x + dy * d0y + dz * d0z
    cx = dy * d0z - dz * d0y
    cy = dz * d0x - dx * d0z
    cz = dx * d0y - dy * d0x
    sin = np.sqrt(cx * cx + cy * cy + cz * cz)
    theta = _atan2_positive(sin, cos)
    bend = (kb * theta / sin if sin > 1e-12 else 0.0) * on
    along = (k * extension + damping * c * vu) * on
    bend_d = bend * cos
    return (along * ux + bend_d * dx - bend * d0x, along * uy + bend_d * dy - bend * d0y,
            along * uz + bend_d * dz - bend * d0z, on)


@numba.njit(**_JIT)
def _spring_forces(r, w, k, c, kb, l0, d0, one_sided, damping, out):
    """Per spring e, from r = x_j - x_i and w = v_j - v_i (both (3, S)): out[0:3, e] the force
    on particle i, N; out[3, e] whether it acts (see :func:`spring_force`). (Four output rows:
    more separate rows stop LLVM from vectorising the loop.)"""
    for e in range(r.shape[1]):
        fx, fy, fz, on = spring_force(r[0, e], r[1, e], r[2, e], w[0, e], w[1, e], w[2, e], k[e],
                                      c[e], kb[e], l0[e], d0[0, e], d0[1, e], d0[2, e],
                                      one_sided[e], damping)
        out[0, e] = fx
        out[1, e] = fy
        out[2, e] = fz
        out[3, e] = on


@numba.njit(**_JIT)
def _particle_forces(x, v, particles, first, second, k, c, kb, l0, d0, one_sided, start, middle,
                     spring, out):
    """out[q] = complete internal force on particle particles[q], from its own springs."""
    for q in range(len(particles)):
        p = particles[q]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for m in range(start[p], start[p + 1]):
            e = spring[m]
            i = first[e]
            j = second[e]
            fx, fy, fz, _ = spring_force(x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2],
                                         v[j, 0] - v[i, 0], v[j, 1] - v[i, 1], v[j, 2] - v[i, 2],
                                         k[e], c[e], kb[e], l0[e], d0[0, e], d0[1, e], d0[2, e],
                                         one_sided[e], 1.0)
            sign = 1.0 if m < middle[p] else -1.0
            a0 += sign * fx
            a1 += sign * fy
            a2 += sign * fz
        out[q, 0] = a0
        out[q, 1] = a1
        out[q, 2] = a2


@numba.njit(**_JIT)
def _internal_forces(x, v, first, second, k, c, kb, l0, d0, one_sided, start, middle, spring,
                     r, w, damping, per_spring, out):
    spring_differences(x, first, second, r)
    if damping:
        spring_differences(v, first, second, w)
    _spring_forces(r, w, k, c, kb, l0, d0, one_sided, 1.0 if damping else 0.0, per_spring)
    gather_springs(start, middle, spring, per_spring, out)


class ForceField:
    """Internal forces of a :class:`SpringNetwork`, with preallocated buffers.

    After :meth:`compute`, ``relative_position`` (3, S) holds x_j - x_i of every spring, m, and
    ``per_spring`` (4, S) the force of every spring on its first particle (rows 0-2, N) and
    whether the spring acts (row 3: 1.0, or 0.0 for a stretched contact-only spring).
    """

    def __init__(self, network: SpringNetwork) -> None:
        self.network = network
        s = network.n_springs
        self.relative_position = np.zeros((3, s))
        self.relative_velocity = np.zeros((3, s))
        self.per_spring = np.zeros((4, s))

    def compute(self, positions: np.ndarray, velocities: np.ndarray, out: np.ndarray,
                damping: bool = True) -> np.ndarray:
        """Internal force on every particle (structural + damping + flexural + repulsive).

        positions : (n, 3) float, m; velocities : (n, 3) float, m/s; out : (n, 3) float buffer
        damping : False leaves the damping term out (an integrator that treats it implicitly)
        returns : out, N
        """
        net = self.network
        _internal_forces(positions, velocities, net.first, net.second, net.stiffness,
                         net.damping, net.bending, net.rest_length, net.rest_direction,
                         net.one_sided, net.adjacency_start, net.adjacency_middle,
                         net.adjacency_spring, self.relative_position, self.relative_velocity,
                         damping, self.per_spring, out)
        return out

    def particle_forces(self, positions: np.ndarray, velocities: np.ndarray,
                        particles: np.ndarray) -> np.ndarray:
        """Complete internal force (damping included) on a few particles, from their springs
        only (cost proportional to their springs, not to the model).

        particles : (k,) int; returns : (k, 3) float, N
        """
        net = self.network
        out = np.zeros((len(particles), 3))
        _particle_forces(positions, velocities, np.ascontiguousarray(particles, np.int64),
                         net.first, net.second, net.stiffness, net.damping, net.bending,
                         net.rest_length, net.rest_direction, net.one_sided, net.adjacency_start,
                         net.adjacency_middle, net.adjacency_spring, out)
        return out


def internal_forces(model: TissueModel, positions: np.ndarray,
                    velocities: np.ndarray) -> np.ndarray:
    """Internal (structural + damping + flexural + repulsive) force on every particle.

    positions : (n, 3) float, m; velocities : (n, 3) float, m/s
    returns : (n, 3) float, N
    """
    out = np.zeros((model.n_particles, 3))
    return ForceField(spring_network(model)).compute(
        np.ascontiguousarray(positions, np.float64), np.ascontiguousarray(velocities, np.float64),
        out)


def gravity_forces(model: TissueModel) -> np.ndarray:
    """External force m_i g on every particle.

    returns : (n, 3) float, N, scene frame
    """
    return model.masses[:, None] * model.gravity[None, :]


def elastic_energy(network: SpringNetwork, positions: np.ndarray) -> float:
    """Potential energy of the springs, J: sum of k e^2 / 2 over the active springs, e the
    extension of the structural term (l - l0, or s - l0 for a contact-only spring; its exact
    potential), plus k_b l0 theta^2 / 2 (the potential of the flexural term at fixed length
    l = l0; the flexural force is not conservative when l varies).

    positions : (n, 3) float, m
    """
    r = positions[network.second] - positions[network.first]
    length = np.linalg.norm(r, axis=1)
    d0 = network.rest_direction.T
    separation = np.einsum('ij,ij->i', r, d0)
    extension = np.where(network.one_sided, separation, length) - network.rest_length
    active = ~network.one_sided | (extension < 0)
    d = r / np.where(length > 0, length, 1.0)[:, None]
    theta = np.arctan2(np.linalg.norm(np.cross(d, d0), axis=1), np.einsum('ij,ij->i', d, d0))
    theta = np.where(np.linalg.norm(d0, axis=1) > 0, theta, 0.0)
    energy = (0.5 * network.stiffness * extension ** 2
              + 0.5 * network.bending * network.rest_length * theta ** 2)
    return float(np.sum(energy[active]))


def kinetic_energy(masses: np.ndarray, velocities: np.ndarray) -> float:
    """sum of m v^2 / 2, J. masses : (n,) kg; velocities : (n, 3) m/s"""
    return float(0.5 * np.sum(masses * np.einsum('ij,ij->i', velocities, velocities)))
