"""The simulation loop: tool contact, forces, update, feedback force.

One :meth:`Engine.step` with the tool pose of this step (scene frame):

1. the swept query of :class:`~.collision.ToolContact` gives the particles the tool touches and
   their targets on its surface; a particle outside the tool stays in contact only if it was
   held in the last step;
2. those particles are set onto the tool surface (displacement-driven contact, velocity =
   displacement / dt) and held; they slide on it without friction (:mod:`.response`);
3. a particle the tissue pulls off the tool is released and integrated freely;
4. internal forces of every spring, plus gravity (:mod:`.forces`);
5. the integrator advances every particle not held (:mod:`.integrators`);
6. particles pushed into another organ are pushed back (:class:`~.collision.TissueCollision`);
7. output: positions, and the feedback force F on the tool, the sum of the internal forces on
   the held contact particles, with its torque about the tool's reference point (N, N m, scene
   frame); F is exactly zero when nothing is held. :meth:`Engine.contact_model` gives the local
   linear model that a haptic loop renders between steps (:mod:`.rendering`).

Parts that no spring joins are simulated as separate islands that rest and sleep on their own
(:mod:`.islands`). The engine is deterministic: the same model, parameters and poses give
bit-identical positions and forces. The reasoning and measured figures are in docs/physics.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.collision import TissueCollision, ToolContact
from soft_tissue_sim.geometry.pose import MAX_DISTANCE_M, Pose
from soft_tissue_sim.geometry.proximity import vertex_normals
from soft_tissue_sim.geometry.tools import Tool
from soft_tissue_sim.jit import JIT

from .forces import ForceField, elastic_energy, gravity_forces, kinetic_energy, spring_network
from .integrators import DEFAULT_INTEGRATOR, INTEGRATORS, SymplecticEuler, explicit_step_limit
from .islands import (SLEEP_SPEED, SLEEP_TIME, Island, at_rest, island_ranges, mark_islands,
                      slower_than)
from .rendering import LinearContactModel, passive
from .response import feedback, move_held, place_and_release, pulls_in, set_held, slide_sweeps

#: s, the time steps an engine may be run at (inclusive): the simulator node's and the
#: headless simulation's range
DT_RANGE = (1e-5, 0.05)


class EngineConfigError(InputError):
    """An engine parameter that cannot be used (unknown integrator, bad time step, a time step
    beyond the explicit integrator's step limit)."""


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


@numba.njit(**JIT)
def _diverged(x, bound):
    """Whether any coordinate of x is non-finite or beyond +-bound."""
    flat = x.reshape(-1)
    inside = True
    for q in range(len(flat)):  # no early exit: the loop vectorises
        inside &= abs(flat[q]) < bound
    return not inside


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
    sleep_speed : m/s, sleep_time : s, the sleeping of the islands (:mod:`.islands`);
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
        if INTEGRATORS[integrator] is SymplecticEuler:
            limit = explicit_step_limit(self.network, model.masses, model.fixed)
            if dt > limit:
                raise EngineConfigError(
                    f'dt = {dt:g} s is beyond the step limit of the explicit integrator on this '
                    f'model: it is stable up to dt = {limit:.3g} s (linearised at rest); use a '
                    'smaller dt or the implicit integrator')
        self._springs = self.network.arrays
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
        passive(self._jacobian)      # as in contact, whatever the warm-up's contact gave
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
            held_contacts, normals, contact_forces, released = place_and_release(
                x, v, contacts, targets, normals, self._was_held, dt, self._springs)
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
            mark_islands(self._island_of, held_contacts, touched)
            mark_islands(self._island_of, released, touched)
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
        set_held(held_contacts, contact_forces, self.model.fixed, f_int, held, self._was_held)
        for b, island in awake:   # exactly at rest before the update: a fixed point
            p = island.particles
            resting[b] = not touched[b] and at_rest(v[p], f_int[p], weight[p], held[p])
        force = torque = self._zero
        if len(held_contacts):
            feedback(x, f_int, held_contacts, normals, pose.position, self._slot, self._springs,
                     self._slide_resistance, self._force, self._torque, self._jacobian)
            force, torque = self._force.copy(), self._torque.copy()
        if len(held_contacts) and not pulls_in(force, held_contacts, self._outward):
            self._model = LinearContactModel(pose.position.copy(), force, torque,
                                             passive(self._jacobian))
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
                mark_islands(self._island_of, self.tissue.moved, pushed)
        for b, island in awake:
            p = island.particles
            still = not (touched[b] or pushed[b]) and slower_than(v[p], self.sleep_speed)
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
        x, v, springs = self.positions, self.velocities, self._springs
        slide_sweeps(x, v, held, normals, forces, self._slide_resistance, self.dt, springs)
        _, surface, normals = self.tool.signed_distance(pose, x[held])
        move_held(x, v, held, surface, self.dt, springs, forces)
        normals = np.ascontiguousarray(normals)
        return normals

    @property
    def diverged(self) -> bool:
        """Whether the last step left a particle non-finite or farther than
        :data:`~.pose.MAX_DISTANCE_M` from the scene origin (the explicit scheme beyond its step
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
