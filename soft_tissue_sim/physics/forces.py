"""Forces of the mass-spring model as numba kernels over flat arrays.

Every spring (i, j) -- structural springs of each organ (Lloyd, Szekely and Harders 2007) and
repulsive springs between organs alike -- exerts on particle i the force

    F = k (l - l0) d  +  c ((v_j - v_i) . d) d  -  k_b theta b

(structural, damping along the spring, flexural toward the rest direction d0; b the unit
vector that turns d toward d0) and -F on particle j. A contact-only interface spring acts only
while compressed along its rest direction d0, s = (x_j - x_i) . d0 < l0, and then along d0:
F = k (s - l0) d0 + c ((v_j - v_i) . d0) d0 - k_b theta b. Gravity m_i g is the one external
force. theta / sin(theta) comes from inlined polynomials (relative error below 1e-10) so that
the per-spring pass vectorises.

The kernels run on one thread in a fixed order, without multiply-add fusion: results are
bit-identical from run to run and from process to process. Positions (n, 3) m, velocities
(n, 3) m/s, forces (n, 3) N; per-spring arrays (S,) or (3, S). The reasoning, the effective
material of the network and the measured figures are in docs/physics.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.jit import JIT

#: Coefficients of atan(t) / t as a polynomial in t^2 on t in [0, 1] (Chebyshev fit of degree
#: 11 weighted for relative error, reweighted to minimax: relative error below 6e-11).
_ATAN = (0.9999999999412307, -0.3333333157110887, 0.19999912047585114, -0.1428398070296034,
         0.1109324082694727, -0.08980237132012532, 0.07245712651420289, -0.05427900194776471,
         0.03420948119126223, -0.016111585110172653, 0.004850893084817599,
         -0.0006847850067838168)
_A0, _A1, _A2, _A3, _A4, _A5, _A6, _A7, _A8, _A9, _A10, _A11 = _ATAN


#: Coefficients of theta / sin(theta) as a polynomial in u = 1 - cos(theta) on u in [0, 1]:
#: Chebyshev interpolation of degree 13 at 200 nodes of values computed to 40 digits (mpmath),
#: in monomials of u (all below 1 in size: well conditioned); relative error 9e-12.
_THETA = (0.9999999999909458, 0.33333333680863975, 0.1333331127649802, 0.0571483517035637,
          0.025325711770841395, 0.012092313071929841, 0.002608641370593332,
          0.011555022517686343, -0.019635001450127657, 0.033562400947153966,
          -0.03546338890078057, 0.025462691576578128, -0.010665893958530695,
          0.0021390285687626583)
_T0, _T1, _T2, _T3, _T4, _T5, _T6, _T7, _T8, _T9, _T10, _T11, _T12, _T13 = _THETA


@numba.njit(inline='always', **JIT)
def _theta_over_sine(u: float) -> float:
    """theta / sin(theta) for u = 1 - cos(theta) in [0, 1] (theta up to 90 degrees), relative
    error below 1e-11: the polynomial _THETA by Estrin's scheme, no division, no square root."""
    u2 = u * u
    u4 = u2 * u2
    return ((((_T0 + _T1 * u) + (_T2 + _T3 * u) * u2) + ((_T4 + _T5 * u) + (_T6 + _T7 * u) * u2)
             * u4) + (((_T8 + _T9 * u) + (_T10 + _T11 * u) * u2) + (_T12 + _T13 * u) * u4)
            * (u4 * u4))


@numba.njit(inline='always', **JIT)
def _angle_over_sine(h: float) -> float:
    """theta / sin(theta) for h = cos(theta / 2) in (0, 1] (theta in [0, pi)), relative error
    below 1e-10. With t = tan(theta / 4) in [0, 1], t^2 = (1 - h) / (1 + h) and
    theta / sin(theta) = 2 (atan(t) / t) / (h (1 + h)), atan(t) / t the polynomial _ATAN in t^2
    evaluated by Estrin's scheme: one division, no library call and short dependency chains
    (the force pass is bound by their latency)."""
    q = 1.0 / (h * (1.0 + h))
    u = (1.0 - h) * h * q
    u2 = u * u
    u4 = u2 * u2
    p = (((_A0 + _A1 * u) + (_A2 + _A3 * u) * u2) + ((_A4 + _A5 * u) + (_A6 + _A7 * u) * u2) * u4
         + ((_A8 + _A9 * u) + (_A10 + _A11 * u) * u2) * (u4 * u4))
    return 2.0 * p * q


@dataclass(eq=False)
class SpringNetwork:
    """The springs of a model as flat arrays for the kernels: the structural springs of every
    organ and the interface springs, each from its lower particle index to its higher one
    (first < second), sorted by (first, second).

    Spring arrays have S entries (s + p, less any left out by :func:`spring_network`); per-spring
    vectors are stored by component, (3, S), so that the arithmetic pass reads contiguous rows.
    ``row_start`` groups the springs by their first particle: those of particle p are
    ``row_start[p]:row_start[p + 1]`` (a row), so that a pass over the rows in order visits
    every spring once, the springs of each row consecutively (:func:`gather_springs`). The CSR
    arrays list, for each particle p, every spring it belongs to:
    ``adjacency_spring[adjacency_start[p]:adjacency_middle[p]]`` those
    whose first particle it is (the spring force F acts on it), then up to
    ``adjacency_start[p + 1]`` those whose second particle it is (-F acts on it), each part in
    increasing spring order.

    first, second : (S,) uint32, particles i < j (unsigned: the kernels index with them without
        a negative-index check)
    stiffness : (S,) float, N/m; damping : (S,) float, N s/m; bending : (S,) float, N/rad
    rest_length : (S,) float, m; rest_direction : (3, S) float, unit d0 (zero where l0 = 0)
    one_sided : (S,) bool, True for contact-only interface springs (they act along d0, and only
        while compressed along it)
    row_start : (n + 1,) uint64
    adjacency_start : (n + 1,) int64; adjacency_middle : (n,) int64; adjacency_spring : (2 S,)
        uint32
    """

    first: np.ndarray
    second: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    bending: np.ndarray
    rest_length: np.ndarray
    rest_direction: np.ndarray
    one_sided: np.ndarray
    row_start: np.ndarray
    adjacency_start: np.ndarray
    adjacency_middle: np.ndarray
    adjacency_spring: np.ndarray

    @property
    def arrays(self) -> tuple:
        """The network's arrays as one tuple, in the order of the fields above: the argument
        ``springs`` of the kernels, which unpack it."""
        return (self.first, self.second, self.stiffness, self.damping, self.bending,
                self.rest_length, self.rest_direction, self.one_sided, self.row_start,
                self.adjacency_start, self.adjacency_middle, self.adjacency_spring)

    @property
    def n_springs(self) -> int:
        return len(self.first)

    @property
    def n_particles(self) -> int:
        return len(self.adjacency_start) - 1


def spring_network(model: TissueModel, rigid: np.ndarray | None = None,
                   particles: slice | None = None) -> SpringNetwork:
    """Flatten the structural and interface springs of ``model`` for the kernels.

    rigid : (n,) bool, optional; the springs between two of these particles are left out (for
        particles that never move, such as the fixed ones of an engine: those springs never
        deform, their forces are exactly zero)
    particles : optional range of particles (``slice(lo, hi)``): the network of the springs
        between them alone, particle lo numbered 0 (for a part of the model that no spring joins
        to the rest: a spring with one end outside is an error)
    """
    pairs = np.concatenate([model.springs, model.interface_pairs]).astype(np.int64)
    # a spring turned end for end is the same spring (r and d0 change sign together)
    pairs = np.sort(pairs, axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    n, lo = model.n_particles, 0
    if particles is not None:
        lo, hi, _ = particles.indices(n)
        inside = (pairs[order] >= lo) & (pairs[order] < hi)
        if np.any(inside[:, 0] != inside[:, 1]):
            raise ValueError(f'springs join particles {lo}-{hi - 1} to the rest of the model')
        order, n = order[inside[:, 0]], hi - lo
    if rigid is not None:
        order = order[~(rigid[pairs[order, 0]] & rigid[pairs[order, 1]])]
    pairs = pairs[order]
    x = model.rest_positions
    rest = np.ascontiguousarray((x[pairs[:, 1]] - x[pairs[:, 0]]).T)       # (3, S)
    pairs -= lo
    length = _lengths(rest)
    direction = np.divide(rest, length, out=np.zeros_like(rest), where=length > 0)
    one_sided = np.concatenate([np.zeros(len(model.springs), bool), ~model.interface_attached])
    count = len(pairs)
    # sort key: particle, then first (0) / second (1) role, then spring index
    role = np.repeat([0, 1], count)
    ends = pairs.T.ravel()
    csr = np.lexsort((np.tile(np.arange(count), 2), role, ends))
    as_first = np.bincount(pairs[:, 0], minlength=n)
    start = np.concatenate([[0], np.cumsum(np.bincount(ends, minlength=n))])
    c = np.ascontiguousarray
    return SpringNetwork(
        first=c(pairs[:, 0], np.uint32), second=c(pairs[:, 1], np.uint32),
        stiffness=c(np.concatenate([model.spring_stiffness, model.interface_stiffness])[order]),
        damping=c(np.concatenate([model.spring_damping, model.interface_damping])[order]),
        bending=c(np.concatenate([model.spring_bending, model.interface_bending])[order]),
        rest_length=c(length), rest_direction=direction, one_sided=c(one_sided[order]),
        row_start=c(np.concatenate([[0], np.cumsum(as_first)]), np.uint64),
        adjacency_start=c(start, np.int64), adjacency_middle=c(start[:-1] + as_first, np.int64),
        adjacency_spring=c(np.tile(np.arange(count), 2)[csr], np.uint32))


@numba.njit(inline='always', **JIT)
def _length(rx, ry, rz):
    """|r|, m: the one expression of a spring's length, so that the rest lengths are bit for bit
    the lengths that the force kernels measure at the rest state (exactly zero force there)."""
    return np.sqrt(rx * rx + ry * ry + rz * rz)


@numba.njit(**JIT)
def _lengths(r):
    """|r[:, e]| for every spring, (S,) m, from r (3, S)."""
    out = np.empty(r.shape[1])
    for e in range(r.shape[1]):
        out[e] = _length(r[0, e], r[1, e], r[2, e])
    return out


@numba.njit(**JIT)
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


@numba.njit(**JIT)
def gather_springs(row_start, second, per_spring, out):
    """out[p] = sum of per_spring[:, e] over the springs e whose first particle is p, minus the
    sum over those whose second particle is p: row by row, the row's sum kept in registers
    and each spring's part subtracted at its second particle (a later row), so that out[p] is
    complete when row p ends.

    row_start : (n + 1,) uint64; second : (S,) uint32; per_spring : (3, S) float;
    out : (n, 3) float
    """
    flat = out.reshape(-1)
    for k in range(len(flat)):
        flat[k] = 0.0
    for p in range(len(row_start) - 1):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for e in range(row_start[p], row_start[p + 1]):
            j = 3 * second[e]
            a0 += per_spring[0, e]
            a1 += per_spring[1, e]
            a2 += per_spring[2, e]
            flat[j] -= per_spring[0, e]
            flat[j + 1] -= per_spring[1, e]
            flat[j + 2] -= per_spring[2, e]
        flat[3 * p] += a0
        flat[3 * p + 1] += a1
        flat[3 * p + 2] += a2


@numba.njit(inline='always', **JIT)
def spring_active(rx, ry, rz, l0, d0x, d0y, d0z, one_sided):
    """1.0 if the spring acts at r = x_j - x_i, 0.0 if it is a contact-only spring that is not
    compressed along its rest direction d0."""
    return 0.0 if (one_sided and rx * d0x + ry * d0y + rz * d0z >= l0) else 1.0


@numba.njit(inline='always', **JIT)
def spring_jacobian(rx, ry, rz, k, kb, l0, d0x, d0y, d0z, one_sided, on, definite):
    """Force derivative of one spring, dF/dr = along u u^T + across (I - u u^T), from
    r = x_j - x_i: returns (ux, uy, uz, along, across), N/m. u is the direction of the
    structural and damping terms (d, or d0 for a contact-only spring). The across term is the
    geometric stiffness k (1 - l0 / l) of the structural term plus the flexural term linearised
    as k_b / l. With ``definite`` the geometric term of a compressed spring (negative) is
    dropped: the positive semidefinite approximation of Baraff and Witkin (1998). ``on`` is 1.0
    for an active spring, 0.0 for an inactive contact-only one (:func:`spring_active`)."""
    length = _length(rx, ry, rz)
    inv = 1.0 / length if length > 0.0 else 0.0
    stretch = 0.0 if one_sided else 1.0 - l0 * inv
    if definite and stretch < 0.0:
        stretch = 0.0
    across = (k * stretch + kb * inv) * on
    if one_sided:
        return d0x, d0y, d0z, k * on, across
    return rx * inv, ry * inv, rz * inv, k * on, across


@numba.njit(inline='always', **JIT)
def spring_force(rx, ry, rz, wx, wy, wz, k, c, kb, l0, d0x, d0y, d0z, one_sided, wide=True):
    """The force of one spring on its first particle i, from r = x_j - x_i and w = v_j - v_i
    (w = 0 leaves the damping term out): returns (fx, fy, fz, on, turned), N, ``on`` as
    :func:`spring_active`, ``turned`` whether the spring has turned by more than 90 degrees from
    its rest direction. ``wide=False`` (a vectorised pass) computes the flexural term for turns
    up to 90 degrees only: the caller computes the ``turned`` springs again with ``wide=True``
    (see the module docstring)."""
    length = _length(rx, ry, rz)
    inv = 1.0 / length if length > 0.0 else 0.0
    dx = rx * inv
    dy = ry * inv
    dz = rz * inv
    separation = rx * d0x + ry * d0y + rz * d0z
    on = spring_active(rx, ry, rz, l0, d0x, d0y, d0z, one_sided)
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
    # theta / sin(theta); no flexural force where sin(theta) is below 1e-12
    turn = 1.0 - cos
    turned = turn > 1.0
    if wide and turned:     # cos(theta / 2) = |d + d0| / 2
        hx = dx + d0x
        hy = dy + d0y
        hz = dz + d0z
        factor = _angle_over_sine(0.5 * np.sqrt(hx * hx + hy * hy + hz * hz))
    else:
        factor = _theta_over_sine(turn)
    bend = (kb * factor if cx * cx + cy * cy + cz * cz > 1e-24 else 0.0) * on
    along = (k * extension + c * vu) * on
    bend_d = bend * cos
    return (along * ux + bend_d * dx - bend * d0x, along * uy + bend_d * dy - bend * d0y,
            along * uz + bend_d * dz - bend * d0z, on, turned)


@numba.njit(inline='always', **JIT)
def _spring_force_of(r, w, k, c, kb, l0, d0, one_sided, e, wide, out):
    """out[0:3, e] = the force of spring e on its first particle (:func:`spring_force`, from
    r, w (3, S)); returns whether the spring has turned by more than 90 degrees."""
    fx, fy, fz, _, turned = spring_force(r[0, e], r[1, e], r[2, e], w[0, e], w[1, e], w[2, e],
                                         k[e], c[e], kb[e], l0[e], d0[0, e], d0[1, e],
                                         d0[2, e], one_sided[e], wide)
    out[0, e] = fx
    out[1, e] = fy
    out[2, e] = fz
    return turned


@numba.njit(**JIT)
def _spring_forces(r, w, k, c, kb, l0, d0, one_sided, out, turned):
    """Per spring e, from r = x_j - x_i and w = v_j - v_i (both (3, S)): out[0:3, e] the force
    on particle i, N (see :func:`spring_force`). turned (S,) uint8, out: the springs turned by
    more than 90 degrees (computed twice, the second time exactly)."""
    count = 0
    for e in range(r.shape[1]):
        flag = _spring_force_of(r, w, k, c, kb, l0, d0, one_sided, e, False, out)
        turned[e] = flag
        count += flag
    if count:       # those turned beyond 90 degrees again, with the wide flexural term
        for e in np.flatnonzero(turned):
            _spring_force_of(r, w, k, c, kb, l0, d0, one_sided, e, True, out)


@numba.njit(inline='always', **JIT)
def _spring_system_of(rx, ry, rz, k, c, kb, l0, d0, one_sided, dt, e, wide, out, u):
    """out[:, e] and u[:, e] of spring e (:func:`_spring_forces_and_system`) from its
    r = x_j - x_i; returns whether the spring has turned by more than 90 degrees."""
    fx, fy, fz, on, turned = spring_force(rx, ry, rz, 0.0, 0.0, 0.0, k[e], c[e], kb[e], l0[e],
                                          d0[0, e], d0[1, e], d0[2, e], one_sided[e], wide)
    ux, uy, uz, along, across = spring_jacobian(rx, ry, rz, k[e], kb[e], l0[e], d0[0, e],
                                                d0[1, e], d0[2, e], one_sided[e], on, True)
    out[0, e] = fx
    out[1, e] = fy
    out[2, e] = fz
    out[3, e] = dt * c[e] * on + dt * dt * (along - across)
    out[4, e] = dt * dt * across
    u[0, e] = ux
    u[1, e] = uy
    u[2, e] = uz
    return turned


@numba.njit(**JIT)
def _spring_forces_and_system(r, k, c, kb, l0, d0, one_sided, dt, out, turned):
    """Per spring e, from r = x_j - x_i (3, S): out[0:3, e] the force on particle i without
    the damping term, N; out[3, e] = a = dt c + dt^2 (k_along - k_across) and
    out[4, e] = b = dt^2 k_across, and r[:, e] replaced by the unit u, so that
    (dt C_e + dt^2 K_e) w = a (u . w) u + b w for a relative vector w (the positive
    semidefinite :func:`spring_jacobian`; a = b = 0 for an inactive spring). turned (S,) uint8,
    out: set for the springs turned by more than 90 degrees, whose force this pass computes with
    the polynomial beyond its range and :func:`_spring_system` computes again (module
    docstring); returns their number. (Measured: a separate pass over the springs for the
    coefficients cost 0.11-0.14 ms; a separate output array for u, 3% of a step; a sixth output
    row of ``out`` stops the vectorisation.)"""
    count = 0
    for e in range(r.shape[1]):
        flag = _spring_system_of(r[0, e], r[1, e], r[2, e], k, c, kb, l0, d0, one_sided, dt, e,
                                 False, out, r)
        turned[e] = flag
        count += flag
    return count


@numba.njit(**JIT)
def particle_forces(x, v, particles, springs, out):
    """out[q] = complete internal force (damping included) on particle particles[q], N, from
    its own springs only (cost proportional to their springs, not to the model).

    x : (n, 3) float, m; v : (n, 3) float, m/s; particles : (k,) int; out : (k, 3) float;
    springs : :attr:`SpringNetwork.arrays`
    """
    first, second, k, c, kb, l0, d0, one_sided, row_start, start, middle, spring = springs
    for q in range(len(particles)):
        p = particles[q]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for m in range(start[p], start[p + 1]):
            e = spring[m]
            i = first[e]
            j = second[e]
            fx, fy, fz, _, _ = spring_force(
                x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2], v[j, 0] - v[i, 0],
                v[j, 1] - v[i, 1], v[j, 2] - v[i, 2], k[e], c[e], kb[e], l0[e], d0[0, e],
                d0[1, e], d0[2, e], one_sided[e])
            sign = 1.0 if m < middle[p] else -1.0
            a0 += sign * fx
            a1 += sign * fy
            a2 += sign * fz
        out[q, 0] = a0
        out[q, 1] = a1
        out[q, 2] = a2


@numba.njit(**JIT)
def _internal_forces(x, v, springs, r, w, per_spring, turned, out):
    first, second, k, c, kb, l0, d0, one_sided, row_start, start, middle, spring = springs
    spring_differences(x, first, second, r)
    spring_differences(v, first, second, w)
    _spring_forces(r, w, k, c, kb, l0, d0, one_sided, per_spring, turned)
    gather_springs(row_start, second, per_spring, out)


@numba.njit(**JIT)
def _spring_system(x, springs, dt, u, per_spring, turned):
    first, second, k, c, kb, l0, d0, one_sided, row_start, start, middle, spring = springs
    spring_differences(x, first, second, u)
    if _spring_forces_and_system(u, k, c, kb, l0, d0, one_sided, dt, per_spring, turned):
        # the springs turned beyond 90 degrees again, with the wide flexural term (u holds unit
        # directions now: r comes from x)
        for e in np.flatnonzero(turned):
            i = first[e]
            j = second[e]
            _spring_system_of(x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2], k, c,
                              kb, l0, d0, one_sided, dt, e, True, per_spring, u)


class ForceField:
    """Internal forces of a :class:`SpringNetwork`, with preallocated buffers.

    After :meth:`compute`, ``vectors`` (3, S) holds r = x_j - x_i of every spring, m, and
    ``per_spring`` (5, S) in rows 0-2 its force on its first particle, N; ``turned`` (S,) marks
    the springs turned by more than 90 degrees (docs/physics.md). After
    :meth:`spring_system`, ``per_spring`` rows 0-2 hold that force without its damping term,
    rows 3-4 the coefficients a, b of the spring's dt C_e + dt^2 K_e = a u u^T + b I, N s/m,
    and ``vectors`` its unit u (see :func:`_spring_forces_and_system`).
    """

    def __init__(self, network: SpringNetwork) -> None:
        self.network = network
        self.springs = network.arrays
        s = network.n_springs
        self.vectors = np.zeros((3, s))
        self.relative_velocity = np.zeros((3, s))
        self.per_spring = np.zeros((5, s))
        self.turned = np.zeros(s, np.uint8)

    def compute(self, positions: np.ndarray, velocities: np.ndarray,
                out: np.ndarray) -> np.ndarray:
        """Internal force on every particle (structural + damping + flexural + repulsive).

        positions : (n, 3) float, m; velocities : (n, 3) float, m/s; out : (n, 3) float buffer
        returns : out, N
        """
        _internal_forces(positions, velocities, self.springs, self.vectors,
                         self.relative_velocity, self.per_spring, self.turned, out)
        return out

    def spring_system(self, positions: np.ndarray, dt: float) -> None:
        """Per spring (not gathered on the particles): the force without the damping term (for
        an integrator that treats damping implicitly) and the coefficients of dt C_e +
        dt^2 K_e at this state, in ``per_spring`` and ``vectors`` (see the class docstring).

        positions : (n, 3) float, m; dt : s
        """
        _spring_system(positions, self.springs, float(dt), self.vectors, self.per_spring,
                       self.turned)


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
