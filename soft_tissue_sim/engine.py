"""The simulation loop of MODEL.md section 5: tool contact, forces, update, feedback force.

One :meth:`Engine.step` with the tool pose of this step (scene frame):

1. Tool contact (patent step 3): the swept query of :class:`~.collision.ToolContact` over the
   tool's motion since the last step gives the surface particles the tool touches and their
   targets on the tool surface.
2. Displacement-driven contact (step 4): those particles are set onto the tool surface, their
   velocity is their displacement over dt; they are held (not integrated) this step, like the
   particles fixed to hard tissue.
3. Forces (steps 6-7): internal forces of every spring at this state, plus gravity.
4. Release: a contact particle whose internal force points out of the tool (f . n > 0, n the
   outward tool normal) is being pulled off the tool by the tissue; it is released and integrated
   freely instead of held (the tool pushes, it does not glue).
5. Update (steps 8-9): the integrator advances every particle that is not held.
6. Tissue against tissue (step 3 for the next step): particles of one organ that the update moved
   into another organ are pushed back to its surface (models with several organs).
7. Output (step 10): positions, and the feedback force on the tool, F = sum of the internal forces
   on the held contact particles (claims 1, 2), in the scene frame, with its torque about the
   tool's reference point; F is exactly zero when nothing is held.

F is the force the tissue exerts on the tool, which the device applies to the user's hand:
pressing down into an organ gives an upward F.

The engine is deterministic: the same model, parameters and sequence of poses give bit-identical
positions and forces (single-threaded kernels, sums in a fixed order). numba compiles its kernels
once (``cache=True`` keeps them on disk); the constructor runs one step off the tissue so that no
compilation happens inside the stepping loop.

Multirate rendering: :meth:`Engine.contact_model` returns the local linear model of the last
step's contact (:class:`LinearContactModel`, like SOFA's LCPForceFeedback), which a haptic loop at
1 kHz evaluates at the latest device position between physics steps when the scene is too large
for the physics to run at 1 kHz itself.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .collision import TissueCollision, ToolContact
from .errors import InputError
from .forces import (ForceField, elastic_energy, gravity_forces, kinetic_energy, spring_network,
                     spring_jacobian)
from .integrators import DEFAULT_INTEGRATOR, INTEGRATORS
from .model import TissueModel
from .tools import Pose, Tool

_JIT = dict(cache=True, error_model='numpy', nogil=True)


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
    iterations : linear-solver iterations of the step (0 for the explicit scheme)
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
    jacobian : (3, 3) K = dF/dx, N/m, symmetric negative semidefinite: minus the sum over the
        held contact particles c of (n_c . K_e n_c) n_c n_c^T over the springs e joining c to a
        particle that is not held (K_e the spring's stiffness, n_c the tool normal at c). Moving
        the tool by dx moves a contact particle by (n_c . dx) n_c (frictionless contact), and
        springs between two held particles add nothing to F. It is the stiffness along the
        contact normals, as SOFA's LCPForceFeedback uses for frictionless contacts: a
        conservative spring, so rendering it is passive.
    :meth:`force_at` is continuous in x and never pulls the tool into the tissue: the component
    of F along F0 is not allowed below zero. Out of contact F0 and K are zero.
    """

    position: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    jacobian: np.ndarray

    def force_at(self, position: np.ndarray) -> np.ndarray:
        """Feedback force (3,) N for the tool reference point at ``position`` (3,) m."""
        f = self.force + self.jacobian @ (np.asarray(position, np.float64) - self.position)
        norm = float(np.linalg.norm(self.force))
        if norm > 0.0:
            u = self.force / norm
            along = float(f @ u)
            if along < 0.0:
                f = f - along * u
        return f


@numba.njit(**_JIT)
def _placement(x, v, contacts, targets, dt):
    """Contact particles onto the tool surface, velocity = displacement / dt."""
    for q in range(len(contacts)):
        i = contacts[q]
        for a in range(3):
            v[i, a] = (targets[q, a] - x[i, a]) / dt
            x[i, a] = targets[q, a]


@numba.njit(**_JIT)
def _add_contact_damping(v, contacts, first, second, k, damping, kb, l0, d0, one_sided, relative,
                         per_spring, start, spring, f_int):
    """Add the damping term of their springs to the internal force of the contact particles
    (for an integrator whose force pass leaves damping to its implicit solve)."""
    for q in range(len(contacts)):
        i = contacts[q]
        for p in range(start[i], start[i + 1]):
            e = spring[p]
            o = second[e] if first[e] == i else first[e]
            ux, uy, uz, _, _ = spring_jacobian(relative[0, e], relative[1, e], relative[2, e],
                                               k[e], kb[e], l0[e], d0[0, e], d0[1, e], d0[2, e],
                                               one_sided[e], per_spring[3, e])
            s = damping[e] * per_spring[3, e] * ((v[o, 0] - v[i, 0]) * ux
                                                 + (v[o, 1] - v[i, 1]) * uy
                                                 + (v[o, 2] - v[i, 2]) * uz)
            f_int[i, 0] += s * ux
            f_int[i, 1] += s * uy
            f_int[i, 2] += s * uz


@numba.njit(**_JIT)
def _feedback(x, f_int, held_contacts, normals, reference, held, first, second, k, kb, l0, d0,
              one_sided, relative, per_spring, start, spring, force, torque, jacobian):
    """Feedback force and torque of the held contact particles (in their ascending order) and
    the normal-projected contact stiffness (see :class:`LinearContactModel`)."""
    for a in range(3):
        force[a] = 0.0
        torque[a] = 0.0
        for b in range(3):
            jacobian[a, b] = 0.0
    for q in range(len(held_contacts)):
        i = held_contacts[q]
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
        nx, ny, nz = normals[q, 0], normals[q, 1], normals[q, 2]
        stiffness = 0.0
        for p in range(start[i], start[i + 1]):
            e = spring[p]
            other = second[e] if first[e] == i else first[e]
            if held[other]:
                continue
            ux, uy, uz, along, across = spring_jacobian(
                relative[0, e], relative[1, e], relative[2, e], k[e], kb[e], l0[e], d0[0, e],
                d0[1, e], d0[2, e], one_sided[e], per_spring[3, e])
            cos = ux * nx + uy * ny + uz * nz
            stiffness += along * cos * cos + across * (1.0 - cos * cos)
        jacobian[0, 0] -= stiffness * nx * nx
        jacobian[0, 1] -= stiffness * nx * ny
        jacobian[0, 2] -= stiffness * nx * nz
        jacobian[1, 1] -= stiffness * ny * ny
        jacobian[1, 2] -= stiffness * ny * nz
        jacobian[2, 2] -= stiffness * nz * nz
    jacobian[1, 0] = jacobian[0, 1]
    jacobian[2, 0] = jacobian[0, 2]
    jacobian[2, 1] = jacobian[1, 2]


class Engine:
    """The soft-tissue simulation of one model and one tool (see the module docstring).

    model : the tissue model
    tool : the tool shape (:mod:`.tools`)
    integrator : a name of :data:`~.integrators.INTEGRATORS` ('implicit', the default, or
        'explicit')
    dt : s, physics time step
    integrator_options : passed to the integrator (``tolerance``, ``max_iterations`` of the
        implicit one)

    State (read it, do not replace the arrays): ``positions`` (n, 3) m and ``velocities`` (n, 3)
    m/s of every particle at the end of the last step, ``internal_forces`` (n, 3) N of the last
    force pass (contact particles on the tool, the others at the start of the step; complete on
    the contact particles, without the damping term elsewhere for the implicit integrator, which
    solves damping implicitly), ``time`` s.
    """

    def __init__(self, model: TissueModel, tool: Tool, integrator: str = DEFAULT_INTEGRATOR,
                 dt: float = 1e-3, **integrator_options) -> None:
        if integrator not in INTEGRATORS:
            raise EngineConfigError(f'integrator must be one of {", ".join(INTEGRATORS)}, '
                                    f'got {integrator!r}')
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise EngineConfigError(f'dt must be a positive number of seconds, got {dt!r}')
        self.model = model
        self.tool = tool
        self.dt = float(dt)
        self.network = spring_network(model)
        self.field = ForceField(self.network)
        self.integrator = INTEGRATORS[integrator](self.network, model.masses, self.dt,
                                                  **integrator_options)
        self.contact = ToolContact(model, tool)
        self.tissue = TissueCollision(model) if len(model.organs) > 1 else None
        n = model.n_particles
        self.positions = np.zeros((n, 3))
        self.velocities = np.zeros((n, 3))
        self.internal_forces = np.zeros((n, 3))
        self._weight = np.ascontiguousarray(gravity_forces(model))
        self._total = np.zeros((n, 3))
        self._held = np.zeros(n, dtype=np.bool_)
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._jacobian = np.zeros((3, 3))
        self.reset()
        self._warm_up()

    def _warm_up(self) -> None:
        """One step with the tool far from the tissue compiles (or loads) every kernel."""
        x = self.model.rest_positions
        far = x.max(axis=0) + 10.0 * (self.tool.bounding_radius + float(np.ptp(x, axis=0).max()))
        self.step(Pose(far))
        self.reset()

    def reset(self) -> None:
        """Back to the rest state: x = X, v = 0, time 0, no contact, no tool pose yet."""
        self.positions[:] = self.model.rest_positions
        self.velocities[:] = 0.0
        self.internal_forces[:] = 0.0
        self.time = 0.0
        self.integrator.reset()
        self._pose: Pose | None = None
        self._model = LinearContactModel(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 3)))

    def step(self, pose: Pose) -> StepResult:
        """Advance one physics step with the tool moving from the last step's pose to ``pose``
        (the first step after construction or :meth:`reset` starts at ``pose``)."""
        x, v, dt = self.positions, self.velocities, self.dt
        start = self._pose if self._pose is not None else pose
        contacts, targets, normals = self.contact.update(x, start, pose)
        contacts = np.ascontiguousarray(contacts, dtype=np.int64)
        normals = np.ascontiguousarray(normals, dtype=np.float64)
        _placement(x, v, contacts, np.ascontiguousarray(targets, dtype=np.float64), dt)
        damped = self.integrator.damped_forces
        f_int = self.field.compute(x, v, self.internal_forces, damping=damped)
        net = self.network
        if not damped:
            _add_contact_damping(v, contacts, net.first, net.second, net.stiffness, net.damping,
                                 net.bending, net.rest_length, net.rest_direction, net.one_sided,
                                 self.field.relative_position, self.field.per_spring,
                                 net.adjacency_start, net.adjacency_spring, f_int)
        pulled = np.einsum('ij,ij->i', f_int[contacts], normals) > 0.0
        held_contacts, released = contacts[~pulled], contacts[pulled]
        held = self._held
        held[:] = self.model.fixed
        held[held_contacts] = True
        np.add(f_int, self._weight, out=self._total)
        self.integrator.advance(self.field, x, v, self._total, held)
        if self.tissue is not None:
            self.tissue.resolve(x, v, skip=held_contacts)
        _feedback(x, f_int, held_contacts, normals[~pulled], pose.position, held, net.first,
                  net.second, net.stiffness, net.bending, net.rest_length, net.rest_direction,
                  net.one_sided, self.field.relative_position, self.field.per_spring, net.adjacency_start,
                  net.adjacency_spring, self._force, self._torque, self._jacobian)
        self.time += dt
        self._pose = pose
        self._model = LinearContactModel(pose.position.copy(), self._force.copy(),
                                         self._torque.copy(), self._jacobian.copy())
        return StepResult(self.time, self._model.force, self._model.torque, held_contacts,
                          released, getattr(self.integrator, 'iterations', 0))

    def contact_model(self) -> LinearContactModel:
        """Local linear contact model of the last step (zero before the first step)."""
        return self._model

    def energy(self) -> float:
        """Kinetic plus elastic energy of the tissue, J (gravity excluded)."""
        return (kinetic_energy(self.model.masses, self.velocities)
                + elastic_energy(self.network, self.positions))
