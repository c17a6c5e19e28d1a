"""The contact response of one physics step (numba kernels): placing the particles the tool
touches onto its surface and releasing those the tissue pulls off it, their frictionless sliding
on the tool, the held set, and the feedback force, torque and Jacobian dF/dx of the held
particles. Positions m, velocities m/s, forces N, (n, 3) float arrays over the model's
particles; ``springs`` the spring network, :attr:`~.forces.SpringNetwork.arrays`.
"""
from __future__ import annotations

import numba
import numpy as np

from soft_tissue_sim.jit import JIT

from .forces import particle_forces, spring_active, spring_jacobian

#: Sweeps per step of the frictionless sliding of the held contact particles on the tool, and the
#: fraction of its tangential force over the summed k + c / dt of its springs that a particle
#: moves by in one sweep (under-relaxed Jacobi: that sum exceeds the tangential stiffness of the
#: particle alone; held neighbours moving together can overshoot by up to 1.4 times, which
#: still converges). Measured on the Hertz indentation (test/test_hertz.py): 3 sweeps of 0.7
#: reach tangential equilibrium within 40 quasi-static steps, none inverting a tet. Contact-only
#: interface springs count even while inactive, which slows the sliding of their particles.
SLIDE_SWEEPS = 3
SLIDE_RELAXATION = 0.7


@numba.njit(**JIT)
def place_and_release(x, v, contacts, targets, normals, was_held, dt, springs):
    """Steps 1-3 of :mod:`.engine` for the particles the tool query returned (contacts
    (c,) ascending, their targets and tool normals (c, 3)): a particle outside the tool (within
    the skin) stays in contact only if it was held in the last step; the others are set onto the
    tool surface, velocity = displacement / dt; those the tissue pulls off the tool (internal
    force along the outward normal) are released, and go back where they were if the tool had
    not pushed them. Returns the held contact particles (h,), the tool normals there (h, 3),
    their complete internal forces at the new state (h, 3), N, and the released particles
    (r,), both ascending."""
    kept = np.empty(contacts.shape[0], np.int64)
    pushed = np.empty(contacts.shape[0], np.bool_)
    m = 0
    for q in range(contacts.shape[0]):
        i = contacts[q]
        inward = ((targets[q, 0] - x[i, 0]) * normals[q, 0] + (targets[q, 1] - x[i, 1])
                  * normals[q, 1] + (targets[q, 2] - x[i, 2]) * normals[q, 2]) > 0.0
        if inward or was_held[i]:
            kept[m] = q
            pushed[m] = inward
            m += 1
    placed = np.empty(m, np.int64)
    before = np.empty((m, 2, 3))
    for t in range(m):
        q = kept[t]
        i = contacts[q]
        placed[t] = i
        for a in range(3):
            before[t, 0, a] = x[i, a]
            before[t, 1, a] = v[i, a]
            v[i, a] = (targets[q, a] - x[i, a]) / dt
            x[i, a] = targets[q, a]
    f = np.empty((m, 3))
    particle_forces(x, v, placed, springs, f)
    held = np.empty(m, np.int64)
    held_normals = np.empty((m, 3))
    held_forces = np.empty((m, 3))
    released = np.empty(m, np.int64)
    h = 0
    r = 0
    restored = False
    for t in range(m):
        q = kept[t]
        i = placed[t]
        if f[t, 0] * normals[q, 0] + f[t, 1] * normals[q, 1] + f[t, 2] * normals[q, 2] > 0.0:
            released[r] = i
            r += 1
            if not pushed[t]:
                restored = True
                for a in range(3):
                    x[i, a] = before[t, 0, a]
                    v[i, a] = before[t, 1, a]
        else:
            held[h] = i
            held_normals[h] = normals[q]
            held_forces[h] = f[t]
            h += 1
    if restored:  # the released particles moved back: the forces on their neighbours changed
        particle_forces(x, v, held[:h], springs, held_forces[:h])
    return held[:h], held_normals[:h], held_forces[:h], released[:r]


@numba.njit(inline='always', **JIT)
def _slide_move(fx, fy, fz, nx, ny, nz, scale):
    """The move of one sliding sweep, m: scale (m/N) times the tangential part f - (f . n) n of
    a force f (N) at the tool normal n."""
    fn = fx * nx + fy * ny + fz * nz
    return scale * (fx - fn * nx), scale * (fy - fn * ny), scale * (fz - fn * nz)


@numba.njit(inline='always', **JIT)
def _slide_scale(resistance):
    """SLIDE_RELAXATION over a particle's summed k + c / dt (0 for one without springs)."""
    return SLIDE_RELAXATION / resistance if resistance > 0.0 else 0.0


@numba.njit(**JIT)
def slide_sweeps(x, v, held, normals, forces, resistance, dt, springs):
    """SLIDE_SWEEPS Jacobi sweeps of the frictionless sliding, in place: each moves every held
    contact particle h = held[q] by :func:`_slide_move` of its internal force forces[q] (N),
    in the tangent plane of the tool normal normals[q], its velocity gaining the move over dt,
    then recomputes the forces. resistance (n,): the summed k + c / dt of each particle's
    springs, N/m."""
    for _ in range(SLIDE_SWEEPS):
        for q in range(len(held)):
            h = held[q]
            mx, my, mz = _slide_move(forces[q, 0], forces[q, 1], forces[q, 2], normals[q, 0],
                                     normals[q, 1], normals[q, 2], _slide_scale(resistance[h]))
            x[h, 0] += mx
            x[h, 1] += my
            x[h, 2] += mz
            v[h, 0] += mx / dt
            v[h, 1] += my / dt
            v[h, 2] += mz / dt
        particle_forces(x, v, held, springs, forces)


@numba.njit(**JIT)
def move_held(x, v, held, targets, dt, springs, forces):
    """Move each held contact particle held[q] to targets[q] (m), its velocity gaining the
    displacement over dt, and recompute its internal force forces[q] (N) there."""
    for q in range(len(held)):
        h = held[q]
        for a in range(3):
            v[h, a] += (targets[q, a] - x[h, a]) / dt
            x[h, a] = targets[q, a]
    particle_forces(x, v, held, springs, forces)


@numba.njit(**JIT)
def _held_force_changes(x, held, slot, moves, springs, out):
    """out[c, q] = change of the internal force on held[q] (N) when the held particles move by
    moves[c, :] (m) and every other particle stays, linearised (the springs' K_e), for each of
    the three columns c; slot : (n,) the index q of each held particle, -1 for the others."""
    first, second, k, _, kb, l0, d0, one_sided, _, start, _, spring = springs
    for q in range(len(held)):
        i = held[q]
        for c in range(3):
            for a in range(3):
                out[c, q, a] = 0.0
        for p in range(start[i], start[i + 1]):
            e = spring[p]
            a, b = first[e], second[e]
            j = b if a == i else a
            rx, ry, rz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
            on = spring_active(rx, ry, rz, l0[e], d0[0, e], d0[1, e], d0[2, e], one_sided[e])
            ux, uy, uz, along, across = spring_jacobian(
                rx, ry, rz, k[e], kb[e], l0[e], d0[0, e], d0[1, e], d0[2, e], one_sided[e], on,
                False)
            r = slot[j]
            for c in range(3):
                # w: the motion of i relative to j; the spring's force on i changes by -K_e w
                wx = moves[c, q, 0] - (moves[c, r, 0] if r >= 0 else 0.0)
                wy = moves[c, q, 1] - (moves[c, r, 1] if r >= 0 else 0.0)
                wz = moves[c, q, 2] - (moves[c, r, 2] if r >= 0 else 0.0)
                uw = (along - across) * (ux * wx + uy * wy + uz * wz)
                out[c, q, 0] -= uw * ux + across * wx
                out[c, q, 1] -= uw * uy + across * wy
                out[c, q, 2] -= uw * uz + across * wz


@numba.njit(**JIT)
def feedback(x, f_int, held_contacts, normals, reference, slot, springs, resistance, force,
             torque, jacobian):
    """Feedback force and torque of the held contact particles (in their ascending order) and
    the Jacobian dF/dx of F with respect to the tool position (see :class:`LinearContactModel`),
    at the state x of the force pass. slot : (n,) int scratch, -1 everywhere (restored)."""
    for a in range(3):
        force[a] = 0.0
        torque[a] = 0.0
    h = len(held_contacts)
    for q in range(h):
        i = held_contacts[q]
        slot[i] = q
        fx, fy, fz = f_int[i, 0], f_int[i, 1], f_int[i, 2]
        force[0] += fx
        force[1] += fy
        force[2] += fz
        rx = x[i, 0] - reference[0]
        ry = x[i, 1] - reference[1]
        rz = x[i, 2] - reference[2]
        torque[0] += ry * fz - rz * fy
        torque[1] += rz * fx - rx * fz
        torque[2] += rx * fy - ry * fx
    # column c: the tool moves by e_c; each held particle q follows it along its normal,
    # (n_q . e_c) n_q, then the sliding sweeps move it by SLIDE_RELAXATION times the tangential
    # part of its force change over its springs' summed k + c / dt (as Engine._slide)
    moves = np.empty((3, h, 3))
    changes = np.empty((3, h, 3))
    for c in range(3):
        for q in range(h):
            for a in range(3):
                moves[c, q, a] = normals[q, c] * normals[q, a]
    _held_force_changes(x, held_contacts, slot, moves, springs, changes)
    for _ in range(SLIDE_SWEEPS):
        for q in range(h):
            scale = _slide_scale(resistance[held_contacts[q]])
            for c in range(3):
                mx, my, mz = _slide_move(changes[c, q, 0], changes[c, q, 1], changes[c, q, 2],
                                         normals[q, 0], normals[q, 1], normals[q, 2], scale)
                moves[c, q, 0] += mx
                moves[c, q, 1] += my
                moves[c, q, 2] += mz
        _held_force_changes(x, held_contacts, slot, moves, springs, changes)
    # dF/dx: the sum of the held particles' force changes (a spring between two of them adds
    # the same change with opposite signs to both)
    for c in range(3):
        for a in range(3):
            total = 0.0
            for q in range(h):
                total += changes[c, q, a]
            jacobian[a, c] = total
    for q in range(h):
        slot[held_contacts[q]] = -1


@numba.njit(**JIT)
def pulls_in(force, held, outward):
    """Whether the feedback force (3,) N points into the tissue: F . sum of the outward surface
    normals at rest of the held particles held (h,) (outward (n, 3)) is negative."""
    nx = ny = nz = 0.0
    for i in held:
        nx += outward[i, 0]
        ny += outward[i, 1]
        nz += outward[i, 2]
    return force[0] * nx + force[1] * ny + force[2] * nz < 0.0


@numba.njit(**JIT)
def set_held(contacts, contact_forces, fixed, f_int, held, was_held):
    """The held particles of this step: held = fixed ones and the contacts (c,); was_held (for
    the next step) = the contacts; f_int of the contacts = their complete internal forces
    contact_forces (c, 3), N."""
    for i in range(len(fixed)):
        held[i] = fixed[i]
        was_held[i] = False
    for q in range(len(contacts)):
        i = contacts[q]
        held[i] = True
        was_held[i] = True
        for a in range(3):
            f_int[i, a] = contact_forces[q, a]
