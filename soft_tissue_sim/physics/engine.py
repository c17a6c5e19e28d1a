"""The simulation loop of MODEL.md section 5: tool contact, forces, update, feedback force.

One :meth:`Engine.step` with the tool pose of this step (scene frame):

1. Tool contact (patent step 3): the swept query of :class:`~.collision.ToolContact` over the
   tool's motion since the last step gives the surface particles the tool touches and their
   targets on the tool surface (no tunnelling). When the motion is short (one sub-step of the
   sweep: no tool point moves more than a quarter of the tool's thickness), the query gives a
   particle inside the tool the closest point of the tool surface, from where it slides (step
   2); over longer motions the sweep carries particles along with the face that met them, which
   suits fast strokes. A particle outside the tool stays in contact only if it was held in the
   last step: however far the tool drew back from it in the step, it is set on the closest
   point of the tool surface, and step 3 lets it go unless the tissue still pushes it onto the
   tool. (Dropped once the tool had moved more than the ``skin`` away, the tissue of a tool
   drawn back faster than skin / dt shot after it into the tool and was caught again the next
   step: the force buzzed at 500 Hz.)
2. Displacement-driven contact (step 4): those particles are set onto the tool surface, their
   velocity is their displacement over dt; they are held (not integrated) this step, like the
   particles fixed to hard tissue. Held on the surface, they slide on it without friction
   (**choice**): :data:`SLIDE_SWEEPS` Jacobi sweeps move each one along the tangential part of its
   internal force (by :data:`SLIDE_RELAXATION` times that force over the summed k + c / dt of its
   springs: a sliding particle's velocity gains its displacement over dt, so its damping resists
   like a stiffness c / dt), in the tangent plane of the tool where it was placed; then one query of
   the tool sets each back onto the closest surface point, so that the tissue under the tool finds
   its tangential equilibrium over a few steps. Without the sliding, the closest point of a tool
   pressing down lies radially out from the tool's centre: the contact dragged the surface outward
   (by 1.1 mm, 49% radial strain, under a 10 mm sphere 4 mm deep, where frictionless Hertz contact
   moves it slightly inward), compressed the tissue under the tool beyond where a spring network
   inverts tets, and the force fell below Hertz's law (test/test_hertz.py).
3. Release, judged at placement, before the sliding: a contact particle whose internal force
   there points out of the tool (f . n > 0, n the outward tool normal) is being pulled off the
   tool by the tissue: it is released and integrated freely instead (the tool pushes, it does
   not glue); if the tool had not pushed it (it came within the skin), it goes back where it
   was. (A particle that the sliding then leaves pulling stays held for this step and is
   released at the next.)
4. Forces (steps 6-7): internal forces of every spring at this state, plus gravity.
5. Update (steps 8-9): the integrator advances every particle that is not held.
6. Tissue against tissue (step 3 for the next step): particles of one organ that the update moved
   into another organ are pushed back to its surface (models with several organs,
   :class:`~.collision.TissueCollision`).
7. Output (step 10): positions, and the feedback force on the tool, F = sum of the internal forces
   (structural, damping, flexural, repulsive) on the held contact particles at the state of step
   4 (claims 1, 2), in the scene frame, with its torque about the tool's reference point; F is
   exactly zero when nothing is held. The force rendered to the user's hand
   (:class:`LinearContactModel`) is zero (**choice**, for the user's safety) where F points into
   the tissue: against the sum of the held particles' outward surface normals at rest. Contact
   is between the tool and the particles, not the surface triangles between them, so a tool
   pressed in deeper than the spacing of the surface particles resolves slips in between them
   (a 5 mm sphere on the default scene's 8 mm liver, about 6 mm deep: it holds a single
   particle, which slides round it and over its top), and the tissue closing over it pushes it
   further in (0.08 N there). Rendered, that force would pull the hand into the organ; zero, the
   organ feels as if it gave way. The tissue is simulated as before, and F (of
   :class:`StepResult`: what the tissue does, which a recording keeps and grading reads) stays
   the sum of the held particles' forces.

F is the force the tissue exerts on the tool, which the device applies to the user's hand:
pressing down into an organ gives an upward F.

Islands (**choice**, as rigid-body engines keep islands): the organs that interface springs
join, directly or through others, form an island (:func:`island_ranges`; in the default scene
the liver with the gallbladder, and the kidney), which no spring joins to the rest, so each has
its own force pass and its own linear solve (:class:`Island`; the solver's tolerance is then
relative to that island alone: while several islands move, their steps differ in the last digits
from those of one solve of them all), and each rests on its own. An
island after whose step it is exactly at rest (every velocity zero, zero total force on every
particle not held, the tool holding none of it, nothing of it pushed out) is at a fixed point:
until the tool touches it or the push-out moves it, the steps skip it, which leaves every bit
of it as it is (the whole default scene before the first touch; the kidney while the liver is
pressed, which saves 11% of such a step). After a release an island only comes close to rest:
its lowest modes are lightly damped (the damping acts along the springs), and the default
scene's liver still wobbles by tens of micrometres 10 s after a press. So an island also falls
asleep (**choice**): once none of its particles has moved faster than ``sleep_speed`` for
``sleep_time`` while the tool touched none of it and nothing of it was pushed out, its
velocities are set to zero and it is skipped as at rest, until the tool touches it or the
push-out moves it (organs that touch with no spring between them and push each other every
step never rest). Over a window of half the lowest period, the speed bounds the amplitude left
(0.1 mm/s for 0.5 s at the defaults, under 16 um for modes above 1 Hz). Measured on the default
scene: it falls asleep 11.7 s after the release of a 6 mm press, 1.6 um from its rest shape, a
few hundredths of a pixel of the demo's view, and each step after that costs what one at rest
does. The decisions depend on the state alone, so they are as deterministic as the steps.

The engine is deterministic: the same model, parameters and sequence of poses give bit-identical
positions and forces on one machine, whatever numba's thread count and in any process
(single-threaded kernels, sums in a fixed order; test/test_integrators.py). numba compiles its
kernels once and keeps them on disk (:mod:`.jit`: a cache named by the package's source); the
constructor runs one step off the tissue and one on it so that no compilation happens inside the
stepping loop.

Speed, measured on this 2-core machine (one thread, bench/physics.py, three runs): a step of the
default scene (5.4k particles) in contact with the bench's probing sphere on the liver takes
0.90-0.95 ms, the kidney's island resting (five runs; 1.01-1.08 ms with every island
simulated; the sliding of step 2 costs 0.025 ms of it), 0.65-0.76 ms on a 5k-particle block,
3.2-3.4 ms on a 20k-particle block; at rest 14-15 us.
Most of it is the implicit solve (:mod:`.integrators`); the springs between two fixed
particles, which never deform, are left out of the engine's network.

Multirate rendering: :meth:`Engine.contact_model` returns the local linear model of the last
step's contact (:class:`LinearContactModel`, like SOFA's LCPForceFeedback), which a haptic loop at
1 kHz evaluates at the latest device position between physics steps when the scene is too large
for the physics to run at 1 kHz itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.collision import TissueCollision, ToolContact
from soft_tissue_sim.geometry.proximity import vertex_normals
from soft_tissue_sim.geometry.tools import MAX_DISTANCE_M, Pose, Tool
from soft_tissue_sim.jit import JIT

from .forces import (ForceField, SpringNetwork, elastic_energy, gravity_forces, kinetic_energy,
                     particle_forces, spring_active, spring_jacobian, spring_network)
from .integrators import DEFAULT_INTEGRATOR, INTEGRATORS, ImplicitEuler, SymplecticEuler

#: Sweeps per step of the frictionless sliding of the held contact particles on the tool, and the
#: fraction of its tangential force over the summed k + c / dt of its springs that a particle
#: moves by in one sweep (under-relaxed Jacobi: that sum exceeds the tangential stiffness of the
#: particle alone; held neighbours moving together can overshoot by up to 1.4 times, which
#: still converges). Measured on the Hertz indentation (test/test_hertz.py): 3 sweeps of 0.7
#: reach tangential equilibrium within 40 quasi-static steps, none inverting a tet. Contact-only
#: interface springs count even while inactive, which slows the sliding of their particles.
SLIDE_SWEEPS = 3
SLIDE_RELAXATION = 0.7

#: degrees; half-angle of the cone around the last step's force within which the local linear
#: contact model renders (:meth:`LinearContactModel.force_at`)
RENDER_CONE_DEGREES = 45.0
_RENDER_SLOPE = math.tan(math.radians(RENDER_CONE_DEGREES))

#: m/s and s: defaults of the sleeping of the tissue (module docstring)
SLEEP_SPEED = 1e-4
SLEEP_TIME = 0.5



class EngineConfigError(InputError):
    """An engine parameter that cannot be used (unknown integrator, bad time step)."""


@dataclass(frozen=True, eq=False)
class StepResult:
    """What one physics step outputs (scene frame).

    time : s, simulated time at the end of the step
    force : (3,) float, N, feedback force of the tissue on the tool (and the user's hand)
    torque : (3,) float, N m, its torque about the tool's reference point
    contacts : (c,) int, ascending, the particles the tool held this step
    released : (r,) int, ascending, particles the tool touched but the tissue pulled off it
    iterations : linear-solver iterations of the step, summed over the islands it simulated (0
        for the explicit scheme and for a step that skipped them all)
    """

    time: float
    force: np.ndarray
    torque: np.ndarray
    contacts: np.ndarray
    released: np.ndarray
    iterations: int


@dataclass(frozen=True, eq=False)
class LinearContactModel:
    """Local linear model of the feedback force around the last physics step:
    F(x) = F0 + K (x - x0) for a tool reference point at x (scene frame, m).

    position : (3,) x0, m, the tool reference point of the step
    force : (3,) F0, N; torque : (3,) N m, held constant
    jacobian : (3, 3) K, N/m: the passive part of dF/dx, the change of the next step's force, which
        is evaluated before the free particles move (elastic part; the damping term follows the
        tool's velocity and stays in F0). Moving the tool by dx moves each held contact particle c
        by (n_c . dx) n_c (n_c the tool normal there), then the sliding sweeps of step 2 move it
        tangentially; each motion changes the forces on the held particles through the springs'
        stiffness matrices K_e (:func:`~.forces.spring_jacobian`), the particles out of contact
        staying where they are. Left out: the tool's curvature (a sideways motion also turns the
        normals, by dx / R on a sphere of radius R, and so the normal forces: about f_n / R of
        lateral stiffness per particle, 10% of K's largest entry in test/test_engine.py's press),
        and the damping's response to the sliding moves, which the real sweeps feel (4.5% of K's
        largest entry at zeta = 1). K is the nearest symmetric negative semidefinite matrix to its
        symmetric part: a conservative spring, so that rendering it is passive, like the contact
        compliance of SOFA's LCPForceFeedback.
    :meth:`force_at` renders F(x) projected onto the cone of forces within
    :data:`RENDER_CONE_DEGREES` of F0 (**choice**: the resultant of a frictionless contact lies
    among the tool normals of its contact particles, which tilt little over the short motion
    between two physics steps). A Euclidean projection onto a convex cone is 1-Lipschitz, so
    the rendered force is continuous in x and never stiffer than K; it never pulls the tool
    into the tissue, and it vanishes where the tool has withdrawn from the tissue (F(x) in the
    cone's polar cone), lateral terms of K included. K itself is passive; the projection is not
    exactly conservative where K is anisotropic (a loop along the cone's boundary can exchange a
    few per cent of |F| times its length), and the model is replaced at every physics step.
    Out of contact F0 and K are zero.
    """

    position: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    jacobian: np.ndarray

    def force_at(self, position: np.ndarray) -> np.ndarray:
        """Feedback force (3,) N for the tool reference point at ``position`` (3,) m."""
        return self.wrench_at(position)[:3]

    def wrench_at(self, position: np.ndarray) -> np.ndarray:
        """Feedback force and torque (6,) N, N m for the tool reference point at ``position``
        (3,) m: the force of :meth:`force_at`, and the torque scaled by the ratio of that
        force's size to F0's (so that it too vanishes once the tool withdraws)."""
        out = np.empty(6)
        _render(self.position, self.force, self.torque, self.jacobian,
                np.asarray(position, np.float64), _RENDER_SLOPE, out)
        return out


@numba.njit(**JIT)
def _render(x0, force, torque, jacobian, position, slope, out):
    """:meth:`LinearContactModel.wrench_at` into out (6,): F = F0 + K (x - x0) projected onto
    the cone of half-angle atan(slope) around F0, and the torque scaled by |F| / |F0| (a numba
    kernel: the simulator answers every tool pose with it, at 1 kHz)."""
    f = force + jacobian @ (position - x0)
    norm = math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
    if norm == 0.0:
        out[:3] = f
        out[3:] = 0.0
        return
    u = force / norm
    along = f[0] * u[0] + f[1] * u[1] + f[2] * u[2]
    lateral = f - along * u
    across = math.sqrt(lateral[0] ** 2 + lateral[1] ** 2 + lateral[2] ** 2)
    if across <= slope * along:            # inside the cone
        out[:3] = f
    elif slope * across <= -along:         # in its polar cone: the projection is the apex
        out[:3] = 0.0
    else:
        along = (along + slope * across) / (1.0 + slope * slope)
        out[:3] = along * u + (slope * along / across) * lateral
    size = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    out[3:] = torque * (size / norm)


@numba.njit(**JIT)
def _place_and_release(x, v, contacts, targets, normals, was_held, dt, first, second, k, c, kb,
                       l0, d0, one_sided, start, middle, spring):
    """Steps 1-3 of the module docstring for the particles the tool query returned (contacts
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
    particle_forces(x, v, placed, first, second, k, c, kb, l0, d0, one_sided, start, middle,
                    spring, f)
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
        particle_forces(x, v, held[:h], first, second, k, c, kb, l0, d0, one_sided, start,
                        middle, spring, held_forces[:h])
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
def _slide_sweeps(x, v, held, normals, forces, resistance, dt, first, second, k, c, kb, l0, d0,
                  one_sided, start, middle, spring):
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
        particle_forces(x, v, held, first, second, k, c, kb, l0, d0, one_sided, start, middle,
                        spring, forces)


@numba.njit(**JIT)
def _move_held(x, v, held, targets, dt, first, second, k, c, kb, l0, d0, one_sided, start,
               middle, spring, forces):
    """Move each held contact particle held[q] to targets[q] (m), its velocity gaining the
    displacement over dt, and recompute its internal force forces[q] (N) there."""
    for q in range(len(held)):
        h = held[q]
        for a in range(3):
            v[h, a] += (targets[q, a] - x[h, a]) / dt
            x[h, a] = targets[q, a]
    particle_forces(x, v, held, first, second, k, c, kb, l0, d0, one_sided, start, middle,
                    spring, forces)


@numba.njit(**JIT)
def _held_force_changes(x, held, slot, moves, first, second, k, kb, l0, d0, one_sided, start,
                        spring, out):
    """out[c, q] = change of the internal force on held[q] (N) when the held particles move by
    moves[c, :] (m) and every other particle stays, linearised (the springs' K_e), for each of
    the three columns c; slot : (n,) the index q of each held particle, -1 for the others."""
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
def _feedback(x, f_int, held_contacts, normals, reference, slot, first, second, k, kb, l0, d0,
              one_sided, start, spring, resistance, force, torque, jacobian):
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
    # part of its force change over its springs' summed k + c / dt (as :meth:`Engine._slide`)
    moves = np.empty((3, h, 3))
    changes = np.empty((3, h, 3))
    for c in range(3):
        for q in range(h):
            for a in range(3):
                moves[c, q, a] = normals[q, c] * normals[q, a]
    args = (first, second, k, kb, l0, d0, one_sided, start, spring)
    _held_force_changes(x, held_contacts, slot, moves, *args, changes)
    for _ in range(SLIDE_SWEEPS):
        for q in range(h):
            scale = _slide_scale(resistance[held_contacts[q]])
            for c in range(3):
                mx, my, mz = _slide_move(changes[c, q, 0], changes[c, q, 1], changes[c, q, 2],
                                         normals[q, 0], normals[q, 1], normals[q, 2], scale)
                moves[c, q, 0] += mx
                moves[c, q, 1] += my
                moves[c, q, 2] += mz
        _held_force_changes(x, held_contacts, slot, moves, *args, changes)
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
def _pulls_in(force, held, outward):
    """Whether the feedback force (3,) N points into the tissue: F . sum of the outward surface
    normals at rest of the held particles held (h,) (outward (n, 3)) is negative."""
    nx = ny = nz = 0.0
    for i in held:
        nx += outward[i, 0]
        ny += outward[i, 1]
        nz += outward[i, 2]
    return force[0] * nx + force[1] * ny + force[2] * nz < 0.0


@numba.njit(**JIT)
def _symmetric_eigen(a):
    """Eigenvalues (3,) and eigenvectors (columns of a (3, 3) orthogonal matrix) of a symmetric
    3x3 matrix by cyclic Jacobi rotations (Golub and Van Loan, 8.5), in place of LAPACK, whose
    call cost 20 us a step: a few sweeps bring the off-diagonal part below rounding."""
    a = a.copy()
    vectors = np.eye(3)
    scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2]) + abs(a[0, 1]) + abs(a[0, 2]) \
        + abs(a[1, 2])
    for _ in range(32):
        if abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2]) <= 1e-17 * scale:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            if a[p, q] == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
            t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # a <- a J, then J^T a, with J the rotation in the (p, q) plane
                akp, akq = a[k, p], a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            for k in range(3):
                vkp, vkq = vectors[k, p], vectors[k, q]
                vectors[k, p] = c * vkp - s * vkq
                vectors[k, q] = s * vkp + c * vkq
    return np.array([a[0, 0], a[1, 1], a[2, 2]]), vectors


@numba.njit(**JIT)
def _passive(jacobian):
    """The nearest symmetric negative semidefinite matrix to the symmetric part of a 3x3
    force Jacobian: a conservative spring that rendering cannot draw energy from."""
    values, vectors = _symmetric_eigen(0.5 * (jacobian + jacobian.T))
    clamped = np.empty((3, 3))
    for i in range(3):  # V min(values, 0) V^T in loops: numba's @ calls BLAS, 10 us a step
        for j in range(3):
            total = 0.0
            for k in range(3):
                total += vectors[i, k] * min(values[k], 0.0) * vectors[j, k]
            clamped[i, j] = total
    return 0.5 * (clamped + clamped.T)


@numba.njit(**JIT)
def _hold(contacts, contact_forces, fixed, f_int, held, was_held):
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


@numba.njit(**JIT)
def _diverged(x, bound):
    """Whether any coordinate of x is non-finite or beyond +-bound."""
    flat = x.reshape(-1)
    inside = True
    for q in range(len(flat)):  # no early exit: the loop vectorises
        inside &= abs(flat[q]) < bound
    return not inside


@numba.njit(**JIT)
def _slower_than(v, speed):
    """Whether every particle moves slower than ``speed`` (v (n, 3) m/s; speed m/s)."""
    limit = speed * speed
    for i in range(v.shape[0]):
        if not v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2] < limit:
            return False
    return True


@numba.njit(**JIT)
def _at_rest(v, f_int, weight, held):
    """Whether every velocity is zero and the total force f_int + weight on every particle not
    held is zero: then an integrator step (and the push-out, which finds nothing new) leaves
    the state as it is."""
    for i in range(v.shape[0]):
        for a in range(3):
            if v[i, a] != 0.0 or (f_int[i, a] + weight[i, a] != 0.0 and not held[i]):
                return False
    return True


@numba.njit(**JIT)
def _mark(island_of, particles, flags):
    """flags[island_of[p]] = True for every particle p of ``particles``."""
    for q in range(len(particles)):
        flags[island_of[particles[q]]] = True


def island_ranges(model: TissueModel) -> list[tuple[tuple[int, ...], slice]]:
    """The organs that springs join (interface springs, and structural springs of a model that
    has any between two organs), directly or through others, in the smallest groups whose
    particles are contiguous ranges (organs lie in the particle array one after the other;
    groups whose ranges interleave are merged): (organ indices, particle range) in particle
    order. No spring joins two groups."""
    organs = len(model.organs)
    pairs = np.concatenate([model.springs, model.interface_pairs]).astype(np.int64)
    ends = model.particle_organ[pairs.reshape(-1, 2)]
    cross = ends[ends[:, 0] != ends[:, 1]]
    graph = coo_matrix((np.ones(len(cross)), (cross[:, 0], cross[:, 1])), (organs, organs))
    _, label = connected_components(graph, directed=False)
    offsets = model.particle_offsets
    groups: list[list] = []   # [lo, hi, organs]; a component's organs span first to last
    components = (np.flatnonzero(label == c) for c in range(label.max() + 1))
    for members in sorted(components, key=lambda m: m[0]):
        lo, hi = int(offsets[members[0]]), int(offsets[members[-1] + 1])
        if groups and lo < groups[-1][1]:
            groups[-1][1] = max(groups[-1][1], hi)
            groups[-1][2] += members.tolist()
        else:
            groups.append([lo, hi, members.tolist()])
    return [(tuple(sorted(members)), slice(lo, hi)) for lo, hi, members in groups]


@dataclass(eq=False)
class Island:
    """A part of the model that no spring joins to the rest (:func:`island_ranges`), simulated
    on its own: its springs, force field and integrator over its particle range (particle
    ``particles.start`` numbered 0). The engine skips an island at rest or asleep."""

    organs: tuple[int, ...]
    particles: slice
    network: SpringNetwork
    field: ForceField
    integrator: ImplicitEuler | SymplecticEuler


class Engine:
    """The soft-tissue simulation of one model and one tool (see the module docstring).

    model : the tissue model
    tool : the tool shape (:mod:`.tools`)
    integrator : a name of :data:`~.integrators.INTEGRATORS` ('implicit', the default, or
        'explicit')
    dt : s, physics time step
    skin : m, contact skin of :class:`~.collision.ToolContact`: a particle within this outside
        the tool surface counts as touching it (one the engine left exactly on the surface stays
        whatever the rounding); a particle not held before must be inside the tool to come into
        contact, one held in the last step stays in contact however far the tool moved (step 1).
    sleep_speed : m/s, sleep_time : s, the sleeping of the tissue (module docstring);
        sleep_speed 0 keeps it awake
    integrator_options : passed to the integrator (``tolerance``, ``velocity_tolerance``,
        ``max_iterations`` of the implicit one)

    State (read it, do not replace the arrays): ``positions`` (n, 3) m and ``velocities`` (n, 3)
    m/s of every particle at the end of the last step, ``internal_forces`` (n, 3) N of the last
    force pass of each island (contact particles on the tool, the others at the start of that
    step; complete on
    the contact particles, without the damping term elsewhere for the implicit integrator, which
    solves damping implicitly; without the springs between two fixed particles, which never
    deform), ``time`` s; ``islands``, the :class:`Island` list, in particle order.
    """

    def __init__(self, model: TissueModel, tool: Tool, integrator: str = DEFAULT_INTEGRATOR,
                 dt: float = 1e-3, skin: float = 1e-4, sleep_speed: float = SLEEP_SPEED,
                 sleep_time: float = SLEEP_TIME, **integrator_options) -> None:
        if integrator not in INTEGRATORS:
            raise EngineConfigError(f'integrator must be one of {", ".join(INTEGRATORS)}, '
                                    f'got {integrator!r}')
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise EngineConfigError(f'dt must be a positive number of seconds, got {dt!r}')
        for name, value in (('sleep_speed', sleep_speed), ('sleep_time', sleep_time)):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise EngineConfigError(f'{name} must be a number >= 0, got {value!r}')
        self.sleep_speed = float(sleep_speed)
        self._sleep_steps = max(1, round(sleep_time / dt))
        self.model = model
        self.tool = tool
        self.dt = float(dt)
        self.network = spring_network(model, rigid=model.fixed)
        self.islands = []
        for organs, particles in island_ranges(model):
            network = spring_network(model, rigid=model.fixed, particles=particles)
            self.islands.append(Island(organs, particles, network, ForceField(network),
                                       INTEGRATORS[integrator](network, model.masses[particles],
                                                               self.dt, **integrator_options)))
        self._island_of = np.zeros(model.n_particles, dtype=np.int64)
        for index, island in enumerate(self.islands):
            self._island_of[island.particles] = index
        k = len(self.islands)
        self._resting = np.zeros(k, dtype=np.bool_)      # at rest or asleep: skipped
        self._quiet = np.zeros(k, dtype=np.int64)        # steps in a row it moved slower
        self._touched = np.zeros(k, dtype=np.bool_)      # the tool holds or released some
        self._pushed = np.zeros(k, dtype=np.bool_)       # the push-out moved some
        self.contact = ToolContact(model, tool, skin=float(skin))
        self.tissue = TissueCollision(model) if len(model.organs) > 1 else None
        n = model.n_particles
        self.positions = np.zeros((n, 3))
        self.velocities = np.zeros((n, 3))
        self.internal_forces = np.zeros((n, 3))
        self._weight = np.ascontiguousarray(gravity_forces(model))
        self._outward = vertex_normals(model.rest_positions, model.surface_triangles)
        net = self.network
        resistance = net.stiffness + net.damping / self.dt
        self._slide_resistance = np.ascontiguousarray(
            np.bincount(net.first, resistance, n) + np.bincount(net.second, resistance, n))
        self._held = np.zeros(n, dtype=np.bool_)
        self._slot = np.full(n, -1, dtype=np.int64)
        self._was_held = np.zeros(n, dtype=np.bool_)
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._jacobian = np.zeros((3, 3))
        self._none = np.zeros(0, dtype=np.int64)
        self._no_forces = np.zeros((0, 3))
        self._zero = np.zeros(3)
        self._zero.flags.writeable = False
        self.reset()
        self._warm_up()

    def _warm_up(self) -> None:
        """Steps that compile (or load from numba's cache) every kernel of the free and the
        contact paths, so that none compiles while a user is touching the tissue (a
        compilation holds the GIL for up to seconds); then back to rest: one with the tool far
        from the tissue, one with it on a surface particle, one moved sideways by its bounding
        radius from there (it meets particles on the way and releases others), each with its
        contact model's rendering (out of contact the model's force and torque are read-only
        zeros, a kernel signature of their own; a contact model's and the reset one's are
        writable, another)."""
        x = self.model.rest_positions
        far = Pose(x.max(axis=0) + 10.0 * (self.tool.bounding_radius
                                           + float(np.ptp(x, axis=0).max())))
        paths = [[far]]
        if len(self.contact.candidates):
            on = x[self.contact.candidates[0]]
            paths.append([Pose(on), Pose(on + [self.tool.bounding_radius, 0.0, 0.0])])
        for path in paths:
            self.reset()  # the contact step starts at its pose: no sweep in from far away
            for pose in path:
                self.step(pose)
                self.contact_model().wrench_at(pose.position)
        self.tool.project(far, x[:1])
        _passive(self._jacobian)      # as in contact, whatever the warm-up's contact gave
        self.reset()
        self.contact_model().wrench_at(far.position)   # a model of writable arrays

    def reset(self) -> None:
        """Back to the rest state: x = X, v = 0, time 0, no contact, no tool pose yet."""
        self.positions[:] = self.model.rest_positions
        self.velocities[:] = 0.0
        self.internal_forces[:] = 0.0
        self.time = 0.0
        for island in self.islands:
            island.integrator.reset()
        self._was_held[:] = False
        self._diverged = False
        self._resting[:] = False
        self._quiet[:] = 0
        self._pose: Pose | None = None
        self._model = LinearContactModel(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 3)))

    def step(self, pose: Pose) -> StepResult:
        """Advance one physics step with the tool moving from the last step's pose to ``pose``
        (the first step after construction or :meth:`reset` starts at ``pose``)."""
        x, v, dt = self.positions, self.velocities, self.dt
        start = self._pose if self._pose is not None else pose
        contacts, targets, normals = self.contact.update(x, start, pose)
        if len(contacts):
            net = self.network
            held_contacts, normals, contact_forces, released = _place_and_release(
                x, v, contacts, targets, normals, self._was_held, dt, net.first, net.second,
                net.stiffness, net.damping, net.bending, net.rest_length, net.rest_direction,
                net.one_sided, net.adjacency_start, net.adjacency_middle, net.adjacency_spring)
            if len(held_contacts):
                normals = self._slide(pose, held_contacts, normals, contact_forces)
        else:
            held_contacts = released = self._none
            contact_forces = self._no_forces
        self._pose = pose
        self.time += dt
        touched, pushed, resting, quiet = self._touched, self._pushed, self._resting, self._quiet
        touched[:] = False
        if len(held_contacts) or len(released):
            _mark(self._island_of, held_contacts, touched)
            _mark(self._island_of, released, touched)
        elif resting.all():
            # the last step left the tissue at rest or asleep and the tool touches nothing:
            # this step would leave it as it is (asleep: as it was)
            return StepResult(self.time, self._zero, self._zero, held_contacts, released, 0)
        awake = [(b, island) for b, island in enumerate(self.islands)
                 if touched[b] or not resting[b]]
        f_int, held, weight = self.internal_forces, self._held, self._weight
        for _, island in awake:
            p = island.particles
            island.integrator.forces(island.field, x[p], v[p], f_int[p])
        _hold(held_contacts, contact_forces, self.model.fixed, f_int, held, self._was_held)
        for b, island in awake:   # exactly at rest before the update: a fixed point
            p = island.particles
            resting[b] = not touched[b] and _at_rest(v[p], f_int[p], weight[p], held[p])
        force = torque = self._zero
        if len(held_contacts):
            net = self.network
            _feedback(x, f_int, held_contacts, normals, pose.position, self._slot, net.first,
                      net.second, net.stiffness, net.bending, net.rest_length,
                      net.rest_direction, net.one_sided, net.adjacency_start,
                      net.adjacency_spring, self._slide_resistance, self._force, self._torque,
                      self._jacobian)
            force, torque = self._force.copy(), self._torque.copy()
        if len(held_contacts) and not _pulls_in(force, held_contacts, self._outward):
            self._model = LinearContactModel(pose.position.copy(), force, torque,
                                             _passive(self._jacobian))
        else:   # nothing held, or the tool slipped in between the surface particles (module doc)
            self._model = LinearContactModel(pose.position.copy(), self._zero, self._zero,
                                             np.zeros((3, 3)))
        iterations = 0
        for _, island in awake:
            p = island.particles
            island.integrator.advance(island.field, x[p], v[p], f_int[p], weight[p], held[p])
            iterations += island.integrator.iterations
        pushed[:] = False
        self._diverged = bool(_diverged(x, MAX_DISTANCE_M))
        if self.tissue is not None and not self._diverged:
            if self.tissue.resolve(x, v, skip=held_contacts):
                _mark(self._island_of, self.tissue.moved, pushed)
        for b, island in awake:
            p = island.particles
            still = not (touched[b] or pushed[b]) and _slower_than(v[p], self.sleep_speed)
            quiet[b] = quiet[b] + 1 if still else 0
            if quiet[b] >= self._sleep_steps:
                v[p] = 0.0                                   # asleep
                resting[b] = True
        resting[pushed] = False           # an island pushed wakes up (one at rest or asleep too)
        quiet[pushed] = 0
        return StepResult(self.time, force, torque, held_contacts, released, iterations)

    def _slide(self, pose: Pose, held: np.ndarray, normals: np.ndarray,
               forces: np.ndarray) -> np.ndarray:
        """The frictionless sliding of step 2 (module docstring) of the held contact particles
        held (h,) on the tool at ``pose``: moves them in place, updates their internal forces
        ``forces`` (h, 3) N in place; returns the tool normals (h, 3) at their new places."""
        x, v, net = self.positions, self.velocities, self.network
        springs = (net.first, net.second, net.stiffness, net.damping, net.bending,
                   net.rest_length, net.rest_direction, net.one_sided, net.adjacency_start,
                   net.adjacency_middle, net.adjacency_spring)
        _slide_sweeps(x, v, held, normals, forces, self._slide_resistance, self.dt, *springs)
        _, surface, normals = self.tool.signed_distance(pose, x[held])
        _move_held(x, v, held, surface, self.dt, *springs, forces)
        normals = np.ascontiguousarray(normals)
        return normals

    @property
    def diverged(self) -> bool:
        """Whether the last step left a particle non-finite or farther than
        :data:`~.tools.MAX_DISTANCE_M` from the scene origin (the explicit scheme beyond its step
        limit): the tissue-tissue push-out was skipped, the state means nothing any more; reset."""
        return self._diverged

    @property
    def resting(self) -> bool:
        """Whether the last step left every island at rest or asleep: until the tool touches
        the tissue, the next steps leave the state as it is and cost almost nothing."""
        return bool(self._resting.all())

    def contact_model(self) -> LinearContactModel:
        """Local linear contact model of the last step (zero before the first step)."""
        return self._model

    def energy(self) -> float:
        """Kinetic plus elastic energy of the tissue, J (gravity excluded; the springs between
        two fixed particles, left out of the engine, stay at rest and hold none)."""
        return (kinetic_energy(self.model.masses, self.velocities)
                + elastic_energy(self.network, self.positions))
