"""Time integrators of the simulation loop (MODEL.md section 5, steps 8-9).

Each integrator advances the particles that are not held (held: fixed to hard tissue, or contact
particles that the tool has already set on its surface, patent step 4) by one step dt, from the
forces that the engine computed at the current state (patent steps 6-7).

``explicit`` -- the patent's literal scheme: positions, then velocities::

    x(t + dt) = x + dt v + dt^2 f / m,      v(t + dt) = (x(t + dt) - x) / dt

which is the semi-implicit (symplectic) Euler method, v' = v + dt f / m, x' = x + dt v'. It
conserves a modified energy (its energy error stays bounded, of order dt) but is only
conditionally stable: dt must stay below about 2 / omega_max of the mesh (MODEL.md: 0.83 ms at
E = 10 kPa and 0.26 ms at E = 100 kPa on a 5k-particle liver mesh); per-spring damping lowers the
limit further.

``implicit`` (the default) -- backward Euler linearised once per step, solved for the new
velocity by the constraint-filtered conjugate gradient of Baraff and Witkin (1998), matrix-free::

    (M + dt C + dt^2 K) v' = M v + dt f_el,   x' = x + dt v'

f_el is the internal force without its damping term plus gravity (the engine's force pass leaves
damping out for this integrator: it is implicit in C), K the spring stiffness in its positive
semidefinite approximation (:func:`~.forces.spring_jacobian`), C the damping along the springs.
Held particles are filtered out of the solve (their rows and columns are zero; the damping drag
of the particles the tool moves on their free neighbours goes to the right-hand side). CG starts
from v' = v, uses the diagonal of the matrix at rest as a Jacobi preconditioner (invariant
under rotation), and stops when the preconditioned residual falls below ``tolerance`` times that
of the right-hand side, or the mass-weighted velocity correction below ``velocity_tolerance``,
or after ``max_iterations``. The per-spring coefficients and differences of the solve are single
precision (the solve is memory-bound), the sums double. Backward Euler is unconditionally stable
and only dissipates: the stability matrix of test/test_integrators.py runs it at dt = 1 ms for
E from 1 kPa to 1 MPa and zeta from 0 to 1 with a moving tool (the stiffest cells reach the
iteration cap and stay stable), and its energy decreases monotonically in free motion.
Implicit Euler damps high frequencies numerically: free vibrations die out faster than zeta
alone would make them.

Why this default, measured on this 2-core machine (one thread, numba; 5k-particle block with
30-41k springs, best of repeated runs; the figures vary by 30% with the load of the machine):

- Implicit Euler costs one force pass (0.35-0.45 ms), one coefficient pass (0.10 ms) and one
  matrix-vector product per CG iteration plus one for the initial residual (0.15-0.23 ms each: a
  vectorised spring pass, a CSR gather). Soft tissue at dt = 1 ms is well conditioned
  (dt^2 k / m is small): 1.5 iterations on average at the default tolerance on a 5 kPa block
  with a probing tool (1.1 ms a step in all), 5 on the default scene while it sags under
  gravity; stiff materials take more, never blow up. Chosen.
- XPBD (Macklin et al. 2016), prototyped with the same numba settings: one Gauss-Seidel sweep of
  the distance constraints costs 0.59 ms on 40.7k springs (14.6 ns per constraint: the sweep is
  sequential, it cannot vectorise) and one of the flexural constraints 0.79 ms, so 1.4 ms per
  iteration, more than a whole implicit step; and a stiff material needs many iterations,
  otherwise it comes out softer than its E and biases the feedback force, whose spring forces
  (MODEL.md) XPBD does not compute (its forces are Lagrange multipliers). Rejected.
- Liu et al. 2013 (local/global, prefactored global matrix): MEASURED.md reports 17 ms per step
  at 5k particles (SuperLU, 5 iterations), and its constant matrix would have to be refactorised
  whenever the set of held contact particles or of compressed contact-only springs changes,
  every few steps while the tool moves. Rejected.
- A 3x3 block-Jacobi preconditioner from the rest state doubled the iterations on the default
  scene sagging under gravity (the blocks rotate with the tissue); one recomputed every step
  cost as much as an iteration (a CSR pass over 6 coefficients per spring). An explicit
  predictor v + dt f / m as CG start made the stiff interface springs overshoot (30 iterations
  instead of 5). Both rejected.
"""
from __future__ import annotations

import numba
import numpy as np

from .forces import (ForceField, SpringNetwork, gather_springs, spring_differences,
                     spring_jacobian)

_JIT = dict(cache=True, error_model='numpy', nogil=True)


@numba.njit(**_JIT)
def _symplectic_euler(x, v, f, inverse_mass, free, dt):
    for p in range(len(x)):
        if free[p]:
            for a in range(3):
                v[p, a] += dt * f[p, a] * inverse_mass[p]
                x[p, a] += dt * v[p, a]


class SymplecticEuler:
    """The patent's explicit scheme, positions then velocities (see the module docstring)."""

    name = 'explicit'
    #: the forces passed to :meth:`advance` include the damping term
    damped_forces = True
    #: linear-solver iterations of the last step (none: the scheme is explicit)
    iterations = 0

    def __init__(self, network: SpringNetwork, masses: np.ndarray, dt: float) -> None:
        self.dt = float(dt)
        self.inverse_mass = np.ascontiguousarray(1.0 / masses)

    def reset(self) -> None:
        """Forget the state carried from step to step (none for this scheme)."""

    def advance(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
                forces: np.ndarray, held: np.ndarray) -> None:
        """Advance the particles that are not held by one step, in place.

        field : the force field that computed ``forces`` at this state
        positions : (n, 3) float, m; velocities : (n, 3) float, m/s
        forces : (n, 3) float, N, total (internal + external) force at this state
        held : (n,) bool, particles that keep their position and velocity
        """
        _symplectic_euler(positions, velocities, forces, self.inverse_mass, ~held, self.dt)


@numba.njit(**_JIT)
def _coefficients(r, per_spring, k, c, kb, l0, d0, one_sided, dt, coef):
    """Per spring, from r = x_j - x_i (3, S) and the active flag per_spring[3]: coef rows 0-2 the
    direction u of its structural and damping terms, row 3 dt c + dt^2 (k_along - k_across),
    row 4 dt^2 k_across, row 5 dt c, so that (dt C_e + dt^2 K_e) w = row3 (u . w) u + row4 w for
    a relative vector w (see :func:`~.forces.spring_jacobian`)."""
    for e in range(r.shape[1]):
        on = per_spring[3, e]
        ux, uy, uz, along, across = spring_jacobian(r[0, e], r[1, e], r[2, e], k[e], kb[e], l0[e],
                                                    d0[0, e], d0[1, e], d0[2, e], one_sided[e],
                                                    on, True)
        damp = dt * c[e] * on
        coef[0, e] = ux
        coef[1, e] = uy
        coef[2, e] = uz
        coef[3, e] = damp + dt * dt * (along - across)
        coef[4, e] = dt * dt * across
        coef[5, e] = damp


@numba.njit(**_JIT)
def _spring_products(u, coef, out):
    """out[:, e] = (dt C_e + dt^2 K_e) u[:, e] for every spring."""
    for e in range(u.shape[1]):
        dx = coef[0, e]
        dy = coef[1, e]
        dz = coef[2, e]
        s = coef[3, e] * (dx * u[0, e] + dy * u[1, e] + dz * u[2, e])
        b = coef[4, e]
        out[0, e] = s * dx + b * u[0, e]
        out[1, e] = s * dy + b * u[1, e]
        out[2, e] = s * dz + b * u[2, e]


@numba.njit(**_JIT)
def _apply(p, masses, free, coef, first, second, start, middle, spring, u, g, out):
    """out = S (M + dt C + dt^2 K) p, S zeroing the rows of held particles."""
    spring_differences(p, first, second, u)
    _spring_products(u, coef, g)
    gather_springs(start, middle, spring, g, out)
    for i in range(len(p)):
        for a in range(3):
            out[i, a] = (masses[i] * p[i, a] - out[i, a]) * free[i]


@numba.njit(**_JIT)
def _held_drag(v, held, free, first, second, start, spring, coef, rhs):
    """rhs[o] += dt c ((v_h . d) d) for each free particle o joined to a moving held particle h:
    the damping drag of the particles the tool moves (their velocity is not solved for)."""
    for h in range(len(v)):
        if not held[h] or (v[h, 0] == 0.0 and v[h, 1] == 0.0 and v[h, 2] == 0.0):
            continue
        for q in range(start[h], start[h + 1]):
            e = spring[q]
            o = second[e] if first[e] == h else first[e]
            if free[o] == 0.0:
                continue
            s = coef[5, e] * (coef[0, e] * v[h, 0] + coef[1, e] * v[h, 1] + coef[2, e] * v[h, 2])
            rhs[o, 0] += s * coef[0, e]
            rhs[o, 1] += s * coef[1, e]
            rhs[o, 2] += s * coef[2, e]


@numba.njit(**_JIT)
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i, 0] * b[i, 0] + a[i, 1] * b[i, 1] + a[i, 2] * b[i, 2]
    return s


@numba.njit(**_JIT)
def _implicit_step(x, v, f, masses, held, free, inverse_diagonal, first, second, k, c, kb, l0,
                   d0, one_sided, start, middle, spring, r, per_spring, dt, tolerance, floor,
                   max_iterations,
                   coef, u, g, w, rhs, res, z, p, ap):
    """One linearised backward-Euler step for the new velocity w = v(t + dt) of the free
    particles, (M + dt C + dt^2 K) w = M v + dt f (f without damping), by preconditioned CG
    from w = v, until r . P^-1 r <= max(tolerance^2 rhs . P^-1 rhs, floor); returns the
    number of CG iterations."""
    n = len(x)
    _coefficients(r, per_spring, k, c, kb, l0, d0, one_sided, dt, coef)
    for i in range(n):
        for a in range(3):
            rhs[i, a] = (masses[i] * v[i, a] + dt * f[i, a]) * free[i]
            w[i, a] = v[i, a] * free[i]
    _held_drag(v, held, free, first, second, start, spring, coef, rhs)
    _apply(w, masses, free, coef, first, second, start, middle, spring, u, g, ap)
    scale = 0.0
    for i in range(n):
        for a in range(3):
            res[i, a] = rhs[i, a] - ap[i, a]
            z[i, a] = res[i, a] * inverse_diagonal[i]
            p[i, a] = z[i, a]
            scale += rhs[i, a] * rhs[i, a] * inverse_diagonal[i]
    rz = _dot(res, z)
    target = max(tolerance * tolerance * scale, floor)
    iterations = 0
    while iterations < max_iterations and rz > target:
        _apply(p, masses, free, coef, first, second, start, middle, spring, u, g, ap)
        pap = _dot(p, ap)
        if pap <= 0.0:
            break
        alpha = rz / pap
        for i in range(n):
            for a in range(3):
                w[i, a] += alpha * p[i, a]
                res[i, a] -= alpha * ap[i, a]
                z[i, a] = res[i, a] * inverse_diagonal[i]
        rz_new = _dot(res, z)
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
        it would still make is below this (a model at rest needs no iterations)
    max_iterations : CG iteration cap per step
    After :meth:`advance`, ``iterations`` is the number of CG iterations of that step.
    """

    name = 'implicit'
    #: the forces passed to :meth:`advance` leave the damping term out: it is solved implicitly
    damped_forces = False

    def __init__(self, network: SpringNetwork, masses: np.ndarray, dt: float,
                 tolerance: float = 1e-2, velocity_tolerance: float = 1e-5,
                 max_iterations: int = 30) -> None:
        self.network = network
        self.dt = float(dt)
        self.tolerance = float(tolerance)
        self.floor = float(np.sum(masses)) * float(velocity_tolerance) ** 2
        self.max_iterations = int(max_iterations)
        self.masses = np.ascontiguousarray(masses, np.float64)
        n, s = network.n_particles, network.n_springs
        # the per-spring coefficients and differences of the solve in single precision (the
        # solve is memory-bound; measured 20% faster per iteration), sums in double precision
        self.coef = np.zeros((6, s), np.float32)
        self.u = np.zeros((3, s), np.float32)
        self.g = np.zeros((3, s))
        self.buffers = [np.zeros((n, 3)) for _ in range(6)]
        self.free = np.zeros(n)
        self.inverse_diagonal = 1.0 / self._rest_diagonal()
        self.iterations = 0

    def _rest_diagonal(self) -> np.ndarray:
        """Mean diagonal entry of M + dt C + dt^2 K per particle at rest, (n,): the Jacobi
        preconditioner, computed once. It is invariant under rotation of the tissue, which the
        3x3 blocks of the rest state are not: measured on the default scene sagging under
        gravity, the rest-state block-Jacobi preconditioner needed twice the iterations."""
        net, dt = self.network, self.dt
        inv_l0 = np.divide(1.0, net.rest_length, out=np.zeros(net.n_springs),
                           where=net.rest_length > 0)
        per_spring = (dt * net.damping + dt * dt * net.stiffness) / 3.0 \
            + dt * dt * net.bending * inv_l0
        ends = np.concatenate([net.first, net.second])
        return self.masses + np.bincount(ends, weights=np.tile(per_spring, 2),
                                         minlength=net.n_particles)

    def reset(self) -> None:
        """Forget any state carried from step to step."""
        self.iterations = 0

    def advance(self, field: ForceField, positions: np.ndarray, velocities: np.ndarray,
                forces: np.ndarray, held: np.ndarray) -> None:
        """Advance the particles that are not held by one step, in place (arguments as
        :meth:`SymplecticEuler.advance`; ``forces`` without the damping term)."""
        net = self.network
        np.logical_not(held, out=self.free, casting='unsafe')
        w, rhs, res, z, p, ap = self.buffers
        self.iterations = _implicit_step(
            positions, velocities, forces, self.masses, held, self.free, self.inverse_diagonal,
            net.first, net.second, net.stiffness, net.damping, net.bending, net.rest_length,
            net.rest_direction, net.one_sided, net.adjacency_start, net.adjacency_middle,
            net.adjacency_spring,
            field.relative_position, field.per_spring, self.dt, self.tolerance, self.floor,
            self.max_iterations, self.coef, self.u, self.g, w, rhs, res, z, p, ap)


#: Integrators by name.
INTEGRATORS = {'implicit': ImplicitEuler, 'explicit': SymplecticEuler}
DEFAULT_INTEGRATOR = 'implicit'
