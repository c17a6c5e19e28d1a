"""Time integrators: advance the particles that are not held by one step dt.

Held particles are those fixed to hard tissue and the contact particles the tool has set on its
surface; the engine computes the forces at the current state first.

``explicit`` -- semi-implicit (symplectic) Euler, positions then velocities::

    x(t + dt) = x + dt v + dt^2 f / m,      v(t + dt) = (x(t + dt) - x) / dt

conditionally stable (dt below about 2 / omega_max of the mesh).

``implicit`` (the default) -- backward Euler linearised once per step, solved for the new
velocity by the constraint-filtered, diagonally preconditioned conjugate gradient of Baraff and
Witkin (1998), matrix-free::

    (M + dt C + dt^2 K) v' = M v + dt f_el,   x' = x + dt v'

f_el the internal force without damping plus gravity, K the positive semidefinite spring
stiffness (:func:`~.forces.spring_jacobian`), C the damping along the springs; held particles
are filtered out of the solve. Unconditionally stable, it only dissipates.

Units SI: positions (n, 3) m, velocities (n, 3) m/s, forces (n, 3) N, masses (n,) kg, dt s. The
choice of scheme, the alternatives measured (XPBD, Macklin et al. 2016; projective dynamics,
Liu et al. 2013) and the timings are in docs/physics.md.
"""
from __future__ import annotations

import numba
import numpy as np

from soft_tissue_sim.jit import JIT

from .forces import ForceField, SpringNetwork, spring_active


@numba.njit(**JIT)
def _symplectic_euler(x, v, f, g, inverse_mass, held, dt):
    for p in range(len(x)):
        if not held[p]:
            for a in range(3):
                v[p, a] += dt * (f[p, a] + g[p, a]) * inverse_mass[p]
                x[p, a] += dt * v[p, a]


#: power iterations of :func:`explicit_step_limit`, and the factor on their estimate (the
#: Rayleigh quotient approaches the largest eigenvalue from below)
POWER_ITERATIONS = 100
POWER_MARGIN = 1.1


def _largest_eigenvalue(network: SpringNetwork, scale: np.ndarray, along: np.ndarray,
                        across: np.ndarray) -> float:
    """Largest eigenvalue of S G S by power iteration, G the stiffness-like matrix of blocks
    along d d^T + across (I - d d^T) per spring at rest, S = diag(scale) (0 on fixed particles).

    scale : (n,) float, 1 / sqrt(mass) or 0; along, across : (S,) float
    """
    first, second = network.first.astype(np.int64), network.second.astype(np.int64)
    d = network.rest_direction.T
    n = len(scale)
    u = np.random.default_rng(0).standard_normal((n, 3)) * (scale > 0)[:, None]
    estimate = 0.0
    for _ in range(POWER_ITERATIONS):
        norm = np.linalg.norm(u)
        if norm == 0.0:
            return 0.0
        u /= norm
        y = u * scale[:, None]
        w = y[second] - y[first]
        dw = np.einsum('ij,ij->i', d, w)
        f = (along - across)[:, None] * dw[:, None] * d + across[:, None] * w
        g = np.zeros((n, 3))
        for a in range(3):
            g[:, a] = np.bincount(first, f[:, a], n) - np.bincount(second, f[:, a], n)
        g = -g * scale[:, None]
        estimate = float(np.sum(u * g))
        u = g
    return estimate


def explicit_step_limit(network: SpringNetwork, masses: np.ndarray, fixed: np.ndarray) -> float:
    """The largest dt at which :class:`SymplecticEuler` is stable on ``network`` linearised at
    rest (docs/physics.md, "The explicit step limit"), s.

    A mode x'' = -omega^2 x - gamma x' is stable under the scheme iff
    dt^2 omega^2 + 2 dt gamma < 4; with a and b the largest eigenvalues of M^-1 K and M^-1 C
    (power iteration, times :data:`POWER_MARGIN`), dt < 4 / (b + sqrt(b^2 + 4 a)).

    network : the springs (:func:`~.forces.spring_network`); masses : (n,) float, kg;
    fixed : (n,) bool, particles that never move
    returns : s, inf when nothing that moves has a spring
    """
    length = network.rest_length
    flexural = np.divide(network.bending, length, out=np.zeros_like(length), where=length > 0)
    scale = np.where(fixed, 0.0, 1.0 / np.sqrt(masses))
    a = POWER_MARGIN * _largest_eigenvalue(network, scale, network.stiffness, flexural)
    b = POWER_MARGIN * _largest_eigenvalue(network, scale, network.damping,
                                           np.zeros_like(length))
    if a <= 0.0 and b <= 0.0:
        return float('inf')
    return float(4.0 / (b + np.sqrt(b * b + 4.0 * a)))


class SymplecticEuler:
    """The patent's explicit scheme, positions then velocities (see the module docstring)."""

    name = 'explicit'
    #: linear-solver iterations of the last step (none: the scheme is explicit)
    iterations = 0

    def __init__(self, network: SpringNetwork, masses: np.ndarray, dt: float) -> None:
        self.dt = float(dt)
        self.inverse_mass = np.ascontiguousarray(1.0 / masses)

    def reset(self) -> None:
        """Forget the state carried from step to step (none for this scheme)."""

    def forces(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
               out: np.ndarray) -> np.ndarray:
        """The internal forces that :meth:`advance` needs at this state (damping included).

        positions : (n, 3) float, m; velocities : (n, 3) float, m/s; out : (n, 3) float buffer
        returns : out, N
        """
        return field.compute(positions, velocities, out)

    def advance(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
                internal: np.ndarray, external: np.ndarray, held: np.ndarray) -> None:
        """Advance the particles that are not held by one step, in place.

        field : the force field that computed ``internal`` at this state (:meth:`forces`)
        positions : (n, 3) float, m; velocities : (n, 3) float, m/s
        internal : (n, 3) float, N, the internal forces of :meth:`forces` at this state (the
            engine may replace those of the particles it holds)
        external : (n, 3) float, N, the external forces (gravity)
        held : (n,) bool, particles that keep their position and velocity
        """
        _symplectic_euler(positions, velocities, internal, external, self.inverse_mass, held,
                          self.dt)


@numba.njit(inline='always', **JIT)
def _spring_product(ux, uy, uz, a, b, wx, wy, wz):
    """(dt C_e + dt^2 K_e) w = a (u . w) u + b w of one spring for a relative vector w."""
    s = a * (ux * wx + uy * wy + uz * wz)
    return s * ux + b * wx, s * uy + b * wy, s * uz + b * wz


@numba.njit(**JIT)
def _gather_and_product(v, masses, u, per_spring, row_start, second, forces, product, diagonal):
    """In one pass over the springs row by row (as :func:`~.forces.gather_springs`): forces,
    the spring forces per_spring[0:3] gathered on every particle, N; product, (M + dt C +
    dt^2 K) v without the filter; diagonal, the inverse of the diagonal of M + dt C + dt^2 K
    (the preconditioner of the solve; each particle's is complete when its row ends).

    v, forces, product, diagonal : (n, 3) float; masses : (n,) kg; u : (3, S) unit;
    per_spring : (5, S) (:meth:`~.forces.ForceField.spring_system`)
    """
    vf = v.reshape(-1)
    ff = forces.reshape(-1)
    pf = product.reshape(-1)
    df = diagonal.reshape(-1)
    for q in range(len(ff)):
        ff[q] = 0.0
        pf[q] = 0.0
        df[q] = 0.0
    for i in range(len(masses)):
        vx = vf[3 * i]
        vy = vf[3 * i + 1]
        vz = vf[3 * i + 2]
        fx = 0.0
        fy = 0.0
        fz = 0.0
        gx = 0.0
        gy = 0.0
        gz = 0.0
        dx = 0.0
        dy = 0.0
        dz = 0.0
        for e in range(row_start[i], row_start[i + 1]):
            j = 3 * second[e]
            sx = per_spring[0, e]
            sy = per_spring[1, e]
            sz = per_spring[2, e]
            fx += sx
            fy += sy
            fz += sz
            ff[j] -= sx
            ff[j + 1] -= sy
            ff[j + 2] -= sz
            ux = u[0, e]
            uy = u[1, e]
            uz = u[2, e]
            a = per_spring[3, e]
            b = per_spring[4, e]
            px, py, pz = _spring_product(ux, uy, uz, a, b, vf[j] - vx, vf[j + 1] - vy,
                                         vf[j + 2] - vz)
            gx += px
            gy += py
            gz += pz
            pf[j] -= px
            pf[j + 1] -= py
            pf[j + 2] -= pz
            cx = a * ux * ux + b
            cy = a * uy * uy + b
            cz = a * uz * uz + b
            dx += cx
            dy += cy
            dz += cz
            df[j] += cx
            df[j + 1] += cy
            df[j + 2] += cz
        m = masses[i]
        ff[3 * i] += fx
        ff[3 * i + 1] += fy
        ff[3 * i + 2] += fz
        pf[3 * i] = m * vx - (pf[3 * i] + gx)
        pf[3 * i + 1] = m * vy - (pf[3 * i + 1] + gy)
        pf[3 * i + 2] = m * vz - (pf[3 * i + 2] + gz)
        df[3 * i] = 1.0 / (df[3 * i] + (m + dx))
        df[3 * i + 1] = 1.0 / (df[3 * i + 1] + (m + dy))
        df[3 * i + 2] = 1.0 / (df[3 * i + 2] + (m + dz))


@numba.njit(**JIT)
def _product(p, masses, free, u, coef, row_start, second, out):
    """out = S (M + dt C + dt^2 K) p, S zeroing the rows of held particles; returns p . out.

    One pass over the springs row by row (as :func:`~.forces.gather_springs`): spring e of row i
    adds g = (dt C_e + dt^2 K_e)(p_j - p_i) to the row's sum and subtracts it at j > i, so that
    out[i] is complete, and goes into p . out, when row i ends.
    p, out : (n, 3) float; u : (3, S) unit; coef : (5, S), rows 3-4 the coefficients a, b of
    each spring's dt C_e + dt^2 K_e = a u u^T + b I
    """
    pf = p.reshape(-1)
    of = out.reshape(-1)
    for q in range(len(of)):
        of[q] = 0.0
    pap = 0.0
    for i in range(len(masses)):
        px = pf[3 * i]
        py = pf[3 * i + 1]
        pz = pf[3 * i + 2]
        ax = 0.0
        ay = 0.0
        az = 0.0
        for e in range(row_start[i], row_start[i + 1]):
            j = 3 * second[e]
            gx, gy, gz = _spring_product(u[0, e], u[1, e], u[2, e], coef[3, e], coef[4, e],
                                         pf[j] - px, pf[j + 1] - py, pf[j + 2] - pz)
            ax += gx
            ay += gy
            az += gz
            of[j] -= gx
            of[j + 1] -= gy
            of[j + 2] -= gz
        m = masses[i]
        keep = free[i]
        ox = (m * px - (of[3 * i] + ax)) * keep
        oy = (m * py - (of[3 * i + 1] + ay)) * keep
        oz = (m * pz - (of[3 * i + 2] + az)) * keep
        of[3 * i] = ox
        of[3 * i + 1] = oy
        of[3 * i + 2] = oz
        pap += px * ox + py * oy + pz * oz
    return pap


@numba.njit(**JIT)
def _held_terms(x, v, held, free, springs, u, coef, dt, rhs, product):
    """For each free particle o joined by spring e to a moving held particle h: rhs[o] +=
    dt c ((v_h . u) u), the damping drag of the particles the tool moves (their velocity is not
    solved for), and product[o] += (dt C_e + dt^2 K_e) v_h, which takes v_h out of the
    product of :func:`_gather_and_product` (the solve starts from v on the free particles,
    zero on the held ones)."""
    first, second, k, c, kb, l0, d0, one_sided, row_start, start, middle, spring = springs
    for h in range(len(v)):
        if not held[h] or (v[h, 0] == 0.0 and v[h, 1] == 0.0 and v[h, 2] == 0.0):
            continue
        for q in range(start[h], start[h + 1]):
            e = spring[q]
            i = first[e]
            j = second[e]
            o = j if i == h else i
            if free[o] == 0.0:
                continue
            on = spring_active(x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2], l0[e],
                               d0[0, e], d0[1, e], d0[2, e], one_sided[e])
            ux, uy, uz = u[0, e], u[1, e], u[2, e]
            s = dt * c[e] * on * (ux * v[h, 0] + uy * v[h, 1] + uz * v[h, 2])
            gx, gy, gz = _spring_product(ux, uy, uz, coef[3, e], coef[4, e], v[h, 0], v[h, 1],
                                         v[h, 2])
            rhs[o, 0] += s * ux
            rhs[o, 1] += s * uy
            rhs[o, 2] += s * uz
            product[o, 0] += gx
            product[o, 1] += gy
            product[o, 2] += gz


@numba.njit(**JIT)
def _implicit_step(x, v, f, g, masses, held, free, springs, u, coef, product, diagonal, dt,
                   tolerance, floor, max_iterations, w, rhs, res, z, p, ap):
    """One linearised backward-Euler step for the new velocity w = v(t + dt) of the free
    particles, (M + dt C + dt^2 K) w = M v + dt (f + g) (f the internal force without damping,
    g the external force), by CG preconditioned with the diagonal, from w = v, until
    r . P^-1 r <= max(tolerance^2 b . P^-1 b, floor), b = rhs - M v_cm (v_cm: the mean velocity
    of the free particles, by mass); returns the number of CG iterations.

    x, v, f, g, w, rhs, res, z, p, ap, product, diagonal : (n, 3) float; masses : (n,) kg;
    held : (n,) bool; free : (n,) float buffer, set to 1.0 for a free particle, 0.0 for a held
    one; u, coef : the spring directions and coefficients at this state; product, diagonal :
    (M + dt C + dt^2 K) v and its inverse diagonal (:func:`_gather_and_product`); product is
    modified; springs : :attr:`~.forces.SpringNetwork.arrays`. Each vector update is one pass
    over the particles with its dot product (summed particle by particle in a fixed order:
    bit-identical from run to run)."""
    n = len(x)
    _, second, _, _, _, _, _, _, row_start, _, _, _ = springs
    mass = 0.0
    mx = 0.0
    my = 0.0
    mz = 0.0
    for i in range(n):
        keep = 0.0 if held[i] else 1.0
        free[i] = keep
        for a in range(3):
            rhs[i, a] = (masses[i] * v[i, a] + dt * (f[i, a] + g[i, a])) * keep
            w[i, a] = v[i, a] * keep
        mass += masses[i] * keep
        mx += masses[i] * w[i, 0]
        my += masses[i] * w[i, 1]
        mz += masses[i] * w[i, 2]
    mean = (mx / mass, my / mass, mz / mass) if mass > 0.0 else (0.0, 0.0, 0.0)
    _held_terms(x, v, held, free, springs, u, coef, dt, rhs, product)
    scale = 0.0
    rz = 0.0
    for i in range(n):
        s = 0.0
        t = 0.0
        for a in range(3):
            inverse = diagonal[i, a]
            res[i, a] = rhs[i, a] - product[i, a] * free[i]
            z[i, a] = res[i, a] * inverse
            p[i, a] = z[i, a]
            moving = rhs[i, a] - masses[i] * mean[a] * free[i]
            s += moving * moving * inverse
            t += res[i, a] * z[i, a]
        scale += s
        rz += t
    target = max(tolerance * tolerance * scale, floor)
    iterations = 0
    while iterations < max_iterations and rz > target:
        pap = _product(p, masses, free, u, coef, row_start, second, ap)
        if pap <= 0.0:
            break
        alpha = rz / pap
        rz_new = 0.0
        for i in range(n):
            t = 0.0
            for a in range(3):
                w[i, a] += alpha * p[i, a]
                res[i, a] -= alpha * ap[i, a]
                z[i, a] = res[i, a] * diagonal[i, a]
                t += res[i, a] * z[i, a]
            rz_new += t
        beta = rz_new / rz
        rz = rz_new
        for i in range(n):
            for a in range(3):
                p[i, a] = z[i, a] + beta * p[i, a]
        iterations += 1
    for i in range(n):
        if free[i] != 0.0:
            for a in range(3):
                v[i, a] = w[i, a]
                x[i, a] += dt * w[i, a]
    return iterations


class ImplicitEuler:
    """Backward Euler with constraint-filtered, preconditioned CG (see the module docstring).

    tolerance : relative residual of the linear solve (preconditioned norm)
    velocity_tolerance : m/s; the solve also stops when the mass-weighted RMS velocity correction
        it would still make is below this (a model at rest needs no iterations). It must stay
        far below the speeds of a settling tissue: at 1e-5 m/s the solves near rest stopped
        after 0-1 iterations, which dissipate almost nothing, and the default scene kept
        wobbling by 60 um at 0.5 mm/s with no end (its energy stalled 10 s after a press);
        at 1e-8 it decays steadily, and in contact the relative ``tolerance`` decides alone.
    max_iterations : CG iteration cap per step
    After :meth:`advance`, ``iterations`` is the number of CG iterations of that step.
    """

    name = 'implicit'

    def __init__(self, network: SpringNetwork, masses: np.ndarray, dt: float,
                 tolerance: float = 1e-2, velocity_tolerance: float = 1e-8,
                 max_iterations: int = 30) -> None:
        self.network = network
        self.springs = network.arrays
        self.dt = float(dt)
        self.tolerance = float(tolerance)
        self.floor = float(np.sum(masses)) * float(velocity_tolerance) ** 2
        self.max_iterations = int(max_iterations)
        self.masses = np.ascontiguousarray(masses, np.float64)
        n = network.n_particles
        self.product = np.zeros((n, 3))
        self.diagonal = np.zeros((n, 3))
        self.buffers = [np.zeros((n, 3)) for _ in range(6)]
        self.free = np.zeros(n)
        self.iterations = 0

    def reset(self) -> None:
        """Forget any state carried from step to step."""
        self.iterations = 0

    def forces(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
               out: np.ndarray) -> np.ndarray:
        """The internal forces that :meth:`advance` needs at this state, without the damping
        term, which the solve treats implicitly (arguments as :meth:`SymplecticEuler.forces`).
        The same pass over the springs prepares the solve of :meth:`advance` at this state:
        the spring coefficients (:meth:`~.forces.ForceField.spring_system`), the product of
        the system matrix with the velocities and its inverse diagonal."""
        field.spring_system(positions, self.dt)
        net = self.network
        _gather_and_product(velocities, self.masses, field.vectors, field.per_spring,
                            net.row_start, net.second, out, self.product, self.diagonal)
        return out

    def advance(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
                internal: np.ndarray, external: np.ndarray, held: np.ndarray) -> None:
        """Advance the particles that are not held by one step, in place (arguments as
        :meth:`SymplecticEuler.advance`; :meth:`forces` must have been called at this
        state)."""
        self.iterations = _implicit_step(
            positions, velocities, internal, external, self.masses, held, self.free, self.springs,
            field.vectors, field.per_spring, self.product, self.diagonal, self.dt, self.tolerance,
            self.floor, self.max_iterations, *self.buffers)


#: Integrators by name.
INTEGRATORS = {'implicit': ImplicitEuler, 'explicit': SymplecticEuler}
DEFAULT_INTEGRATOR = 'implicit'
