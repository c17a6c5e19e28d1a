"""The simulation loop: feedback force, contact release, fixed particles, determinism, recovery,
organ interfaces, sag under gravity and the local contact model."""
import dataclasses
import importlib
import pkgutil

import numba
import numpy as np
import pytest
import trimesh

import soft_tissue_sim
from soft_tissue_sim.building.assembly import OrganPart, assemble_model
from soft_tissue_sim.building.creation import block_model, box_tetmesh
from soft_tissue_sim.building.model import InterfaceInfo, Material
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.tools import CapsuleTool, MeshTool, Pose, SphereTool
from soft_tissue_sim.physics import forces
from soft_tissue_sim.physics.engine import Engine, EngineConfigError
from soft_tissue_sim.physics.islands import island_ranges
from soft_tissue_sim.physics.rendering import RENDER_CONE_DEGREES

RADIUS = 0.006
TOP = 0.01                      # top face of the test blocks, m


def block(zeta=0.3, beta=0.1, gravity=(0.0, 0.0, -9.8), youngs_modulus=5e3):
    """40 x 40 x 20 mm, 4 mm edges, bottom fixed."""
    return block_model(np.array([0.04, 0.04, 0.02]), 0.004,
                       Material(youngs_modulus, 1000.0, zeta, beta), fixed_below=-0.0099,
                       gravity=gravity)


def pressing(depth: float, x: float = 0.0, y: float = 0.0) -> Pose:
    """The sphere with its lowest point ``depth`` below the block's rest top face."""
    return Pose([x, y, TOP + RADIUS - depth])


def press_slide_retract(steps: int = 900):
    """Press 4 mm, slide 8 mm sideways, lift off; one pose per 1 ms step."""
    poses = []
    for k in range(steps):
        s = k / steps
        depth = 0.004 * min(1.0, 3 * s) if s < 2 / 3 else 0.004 - 0.012 * (s - 2 / 3) * 3
        poses.append(pressing(depth, x=0.008 * min(1.0, max(0.0, 3 * s - 1))))
    return poses


@pytest.mark.parametrize('integrator', ['implicit', 'explicit'])
def test_feedback_force_is_the_internal_force_on_the_contact_particles(integrator):
    model = block(youngs_modulus=1e3)         # soft enough for the explicit scheme at 1 ms
    engine = Engine(model, SphereTool(RADIUS), integrator)
    checked = 0
    for k, pose in enumerate(press_slide_retract(600)):
        x, v = engine.positions.copy(), engine.velocities.copy()
        result = engine.step(pose)
        if len(result.contacts) == 0 or len(result.released) or k % 20:
            continue
        # the state the forces were computed at: contact particles on the tool, others as before
        c = result.contacts
        x[c], v[c] = engine.positions[c], engine.velocities[c]
        f = forces.internal_forces(model, x, v)[c]
        assert np.allclose(result.force, f.sum(axis=0), rtol=1e-9, atol=1e-12)
        torque = np.cross(engine.positions[c] - pose.position, f).sum(axis=0)
        assert np.allclose(result.torque, torque, rtol=1e-9, atol=1e-14)
        checked += 1
    assert checked >= 10


def test_force_is_exactly_zero_out_of_contact_and_pushes_the_hand_up():
    engine = Engine(block(), SphereTool(RADIUS))
    result = engine.step(pressing(-0.005))
    assert len(result.contacts) == 0
    assert np.array_equal(result.force, np.zeros(3)) and np.array_equal(result.torque, np.zeros(3))
    model = engine.contact_model()
    assert np.array_equal(model.force, np.zeros(3)) and np.array_equal(model.jacobian,
                                                                      np.zeros((3, 3)))
    for k in range(200):
        result = engine.step(pressing(0.004 * min(1.0, k / 100)))
    assert result.force[2] > 0.05                      # pressing down pushes the hand up
    for k in range(200):
        result = engine.step(pressing(0.004 - 0.0001 * k))
    assert len(result.contacts) == 0
    assert np.array_equal(result.force, np.zeros(3))


def test_a_tool_that_slips_in_between_the_particles_never_pulls_the_hand_in():
    # a 3 mm sphere on a block of 8 mm edges, pressed 12 mm at a top particle: the particle
    # slides round it and over its top, where it pushed the tool in (-0.076 N)
    model = block_model(np.array([0.048, 0.048, 0.024]), 0.008,
                        Material(5e3, 1000.0, 0.3, 0.1), fixed_below=-0.0119, gravity=(0, 0, 0))
    top = model.rest_positions[:, 2].max()
    engine = Engine(model, SphereTool(0.003))
    pulled = 0
    for k in range(700):
        result = engine.step(Pose([0.0, 0.0, top + 0.003 - 0.012 * min(1.0, k / 1000)]))
        rendered = engine.contact_model()
        assert rendered.force[2] >= 0.0
        if result.force[2] < 0.0:       # the tissue pulls the tool in: nothing is rendered
            pulled += 1
            assert len(result.contacts) and not rendered.force.any()
            assert not rendered.torque.any() and not rendered.jacobian.any()
        else:                           # else the rendering is the step's force
            assert np.array_equal(rendered.force, result.force)
    assert pulled > 20                  # the rule was needed
    assert engine.contact_model().force_at([0.0, 0.0, top - 0.004]).tolist() == [0.0, 0.0, 0.0]


def test_the_tool_does_not_glue_tissue_that_pulls_away():
    model = block()
    engine = Engine(model, SphereTool(RADIUS))
    released, lifted = 0, 0.0
    for pose in press_slide_retract():
        result = engine.step(pose)
        released += len(result.released)
        c = result.contacts
        # no held particle is pulled off the tool by the tissue: its force points into the tool
        normal = engine.positions[c] - pose.position
        normal /= np.linalg.norm(normal, axis=1)[:, None]
        assert np.all(np.einsum('ij,ij->i', engine.internal_forces[c], normal) <= 0.0)
        lifted = max(lifted, (engine.positions[:, 2] - model.rest_positions[:, 2]).max())
    assert released > 0                                # the trailing edge of the slide lets go
    assert lifted < 2e-4                               # the lifting tool never pulls tissue up
    assert len(result.contacts) == 0 and np.array_equal(result.force, np.zeros(3))


@pytest.mark.parametrize('speed', [0.2, 0.5])
def test_a_tool_drawn_back_fast_lets_go_of_the_tissue_smoothly(speed):
    # drawn back farther than the skin in a step (0.1 mm: 0.1 m/s at 1 ms), the tool dropped the
    # particles it held; the tissue shot after it into the tool, was held again the next step,
    # dropped the one after: the force buzzed at 500 Hz and tissue showed inside the tool
    model = block(zeta=0.05)
    engine = Engine(model, SphereTool(RADIUS))
    for k in range(400):
        engine.step(pressing(min(0.004, 2e-5 * (k + 1))))
    depth, forces, deepest = 0.004, [], 0.0
    for k in range(100):
        depth -= speed * min(1.0, (k + 1) / 20) * 1e-3       # at full speed after 20 ms
        pose = pressing(depth)
        forces.append(engine.step(pose).force[2])
        inside = RADIUS - np.linalg.norm(engine.positions - pose.position, axis=1)
        deepest = max(deepest, inside.max())
    forces = np.array(forces)
    ends = np.flatnonzero(forces == 0.0)[0]
    assert forces[0] > 0.1 and not forces[ends:].any()        # contact ends once
    assert np.all(np.diff(forces[:ends]) < 0.0)                # the force falls step by step
    assert deepest < 1e-4                      # tissue 0.1 mm inside the tool at most (was 0.6)


@pytest.mark.parametrize('integrator', ['implicit', 'explicit'])
def test_tissue_at_rest_stays_exactly_at_rest(integrator):
    model = block(gravity=(0.0, 0.0, 0.0))
    engine = Engine(model, SphereTool(RADIUS), integrator, dt=5e-4)   # the explicit step limit
    for _ in range(3):
        result = engine.step(pressing(-0.01))
    assert np.array_equal(engine.positions, model.rest_positions)
    assert np.array_equal(engine.velocities, np.zeros_like(engine.velocities))
    assert np.array_equal(result.force, np.zeros(3))


def test_fixed_particles_stay_and_the_others_move():
    model = block()
    engine = Engine(model, SphereTool(RADIUS))
    moved = 0.0
    for pose in press_slide_retract(300):
        engine.step(pose)
        assert np.array_equal(engine.positions[model.fixed], model.rest_positions[model.fixed])
        assert np.all(engine.velocities[model.fixed] == 0.0)
        moved = max(moved, np.linalg.norm(engine.positions - model.rest_positions, axis=1).max())
    assert moved > 0.003


@pytest.mark.parametrize('integrator', ['implicit', 'explicit'])
def test_runs_are_bit_identical(integrator):
    model = block(youngs_modulus=1e3)
    poses = press_slide_retract(400)
    runs = []
    for _ in range(2):
        engine = Engine(model, SphereTool(RADIUS), integrator)
        forces_, torques = [], []
        for pose in poses:
            result = engine.step(pose)
            forces_.append(result.force)
            torques.append(result.torque)
        runs.append((engine.positions.copy(), engine.velocities.copy(), np.array(forces_),
                     np.array(torques)))
        engine.reset()                                   # a reset engine replays identically
        for pose in poses:
            result = engine.step(pose)
        assert np.array_equal(engine.positions, runs[-1][0])
        assert np.array_equal(result.force, runs[-1][2][-1])
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def recovery(beta: float) -> np.ndarray:
    """Press 6 mm, hold, lift off; the largest displacement from rest at every step after."""
    model = block(zeta=0.1, beta=beta, gravity=(0.0, 0.0, 0.0))
    engine = Engine(model, SphereTool(0.008))
    for k in range(500):
        engine.step(Pose([0.0, 0.0, TOP + 0.008 - 0.006 * min(1.0, k / 200)]))
    assert np.linalg.norm(engine.positions - model.rest_positions, axis=1).max() > 0.005
    trace = []
    for k in range(1000):
        engine.step(Pose([0.0, 0.0, TOP + 0.002 + 0.004 * k]))
        trace.append(np.linalg.norm(engine.positions - model.rest_positions, axis=1).max())
    return np.array(trace)


def test_press_hold_release_recovers_the_rest_shape_and_bending_speeds_it_up():
    size = 0.04
    plain, bending = recovery(beta=0.0), recovery(beta=0.2)
    assert plain[-1] < 0.01 * size and bending[-1] < 0.01 * size
    # time to come back within 0.1% of the size: the flexural springs shorten it
    t_plain = np.argmax(plain < 0.001 * size)
    t_bending = np.argmax(bending < 0.001 * size)
    assert 0 < t_bending < 0.8 * t_plain


def settle(engine: Engine, seconds: float) -> list[float]:
    """Press 6 mm (0.4 s), lift off, and step for ``seconds`` with the tool away; the energy
    after each of those steps, J."""
    for k in range(400):
        engine.step(Pose([0.003, 0.002, TOP + 0.008 - 0.006 * min(1.0, k / 200)]))
    energy = []
    for _ in range(round(seconds / engine.dt)):
        engine.step(Pose([0.0, 0.0, 0.2]))
        energy.append(engine.energy())
    return energy


def test_released_tissue_keeps_losing_energy_at_the_default_solver_tolerances():
    # the solver's velocity floor once stopped the solves near rest after 0-1 iterations, which
    # dissipate nothing: the energy stalled at 1e-8 of the press's (E(4 s) / E(1 s) = 0.05)
    model = block(zeta=0.2, beta=0.05, gravity=(0.0, 0.0, 0.0))
    energy = settle(Engine(model, SphereTool(0.008), sleep_speed=0.0), 4.0)
    assert energy[3999] < 1e-3 * energy[999]


def test_released_tissue_falls_asleep_near_its_rest_shape_and_wakes_on_a_touch():
    model = block(zeta=0.2, beta=0.05, gravity=(0.0, 0.0, 0.0))
    runs = []
    for _ in range(2):
        engine = Engine(model, SphereTool(0.008))
        settle(engine, 3.0)
        runs.append(engine.positions.copy())
        asleep = engine.positions.copy()
        assert engine.resting
        assert np.array_equal(engine.velocities, np.zeros_like(engine.velocities))
        assert np.abs(asleep - model.rest_positions).max() < 1e-5
        engine.step(Pose([0.0, 0.0, 0.2]))
        assert np.array_equal(engine.positions, asleep)    # asleep: the step leaves it as it is
    assert np.array_equal(*runs)                             # and it falls asleep identically
    for k in range(100):                                     # a touch wakes it
        result = engine.step(Pose([0.0, 0.0, TOP + 0.008 - 0.002 * min(1.0, k / 50)]))
    assert len(result.contacts) and result.force[2] > 0.0 and not engine.resting
    assert not np.array_equal(engine.positions, asleep)


def separate_blocks(count: int, apart: np.ndarray = np.array([0.06, 0.0, 0.0]),
                    fixed: bool = True):
    """``count`` blocks like :func:`block` (zeta 0.3, beta 0.1, no gravity), each ``apart``
    from the last, no spring between them (one island each); the first's bottom fixed, and
    the others' if ``fixed``."""
    parts = []
    for index in range(count):
        x, tets = box_tetmesh(np.array([0.04, 0.04, 0.02]), 0.004, center=index * apart)
        bottom = x[:, 2] <= index * apart[2] - 0.0099
        parts.append(OrganPart(f'block{index}', x, tets, Material(5e3, 1000.0, 0.3, 0.1),
                               fixed=bottom if fixed or index == 0 else np.zeros(len(x), bool)))
    return assemble_model(parts, [], [], 'scene', np.zeros(3))


def test_islands_are_the_organs_that_springs_join_and_split_the_network_exactly():
    def part(name, center, fixed=False):
        x, tets = box_tetmesh(np.array([0.02, 0.02, 0.01]), 0.004, center=np.array(center))
        return OrganPart(name, x, tets, Material(5e3, 1000.0, 0.3, 0.1),
                         fixed=x[:, 2] <= center[2] - 0.0049 if fixed else None)

    # A and B side by side, C on A and D on B, E apart; organ particle ranges in that order
    parts = [part('A', [0.0, 0.0, 0.0], fixed=True), part('B', [0.0205, 0.0, 0.0]),
             part('C', [0.0, 0.0, 0.0105]), part('D', [0.0205, 0.0, 0.0105]),
             part('E', [0.2, 0.0, 0.0])]
    attached_ac = InterfaceInfo(('A', 'C'), 0.002, 100.0, 0.3, 0.1, True)
    contact_db = InterfaceInfo(('D', 'B'), 0.002, 100.0, 0.3, 0.0, False)
    for interfaces, expected in (([], [(0,), (1,), (2,), (3,), (4,)]),
                                 ([contact_db], [(0,), (1, 2, 3), (4,)]),  # B-D spans C
                                 ([attached_ac, contact_db], [(0, 1, 2, 3), (4,)])):
        model = assemble_model(parts, interfaces, [], 'scene', np.zeros(3))
        ranges = island_ranges(model)
        assert [organs for organs, _ in ranges] == expected
        whole = forces.spring_network(model, rigid=model.fixed)

        def springs(net, start):
            return {(int(i) + start, int(j) + start): (
                net.stiffness[e], net.damping[e], net.bending[e], net.rest_length[e],
                tuple(net.rest_direction[:, e]), net.one_sided[e])
                for e, (i, j) in enumerate(zip(net.first, net.second))}

        union = {}
        for _, particles in ranges:
            union.update(springs(forces.spring_network(model, rigid=model.fixed,
                                                       particles=particles), particles.start))
        assert union == springs(whole, 0) and len(union) == whole.n_springs
    # a structural spring between two organs (a hand-made model) joins their islands too
    model = assemble_model(parts[:2], [], [], 'scene', np.zeros(3))
    boundary = int(model.particle_offsets[1])
    model = dataclasses.replace(
        model, springs=np.vstack([model.springs, [[boundary - 1, boundary]]]),
        spring_stiffness=np.append(model.spring_stiffness, 10.0),
        spring_damping=np.append(model.spring_damping, 0.01),
        spring_bending=np.append(model.spring_bending, 0.0))
    assert [organs for organs, _ in island_ranges(model)] == [(0, 1)]
    with pytest.raises(ValueError, match='join'):
        forces.spring_network(model, particles=slice(0, boundary))


def test_an_island_is_simulated_on_its_own_and_one_at_rest_is_skipped():
    alone, pair = separate_blocks(1), separate_blocks(2)
    n = alone.n_particles
    engines = [Engine(alone, SphereTool(RADIUS)), Engine(pair, SphereTool(RADIUS))]
    assert [island.particles for island in engines[1].islands] == [slice(0, n),
                                                                   slice(n, 2 * n)]
    for pose in press_slide_retract(400):
        one, two = (engine.step(pose) for engine in engines)
        # the same bits as the first block alone, the second never leaves its rest state
        assert np.array_equal(one.force, two.force) and one.iterations == two.iterations
        assert np.array_equal(engines[0].positions, engines[1].positions[:n])
        assert np.array_equal(engines[1].positions[n:], pair.rest_positions[n:])
    # the second wakes when the tool presses it
    engine = engines[1]
    for k in range(100):
        result = engine.step(Pose([0.06, 0.0, TOP + RADIUS - 0.003 * min(1.0, k / 50)]))
    assert result.force[2] > 0.0 and np.all(result.contacts >= n)
    assert not np.array_equal(engine.positions[n:], pair.rest_positions[n:])


def test_an_island_at_rest_wakes_when_another_organ_pushes_into_it():
    # a free block 1 mm above a block with its bottom fixed; the tool pushes it down into it
    model = separate_blocks(2, apart=np.array([0.0, 0.0, 0.021]), fixed=False)
    n = model.n_particles // 2
    engine = Engine(model, SphereTool(0.008))
    pushed = False
    for k in range(300):
        engine.step(Pose([0.0, 0.0, 0.021 + TOP + 0.008 - 0.004 * min(1.0, k / 150)]))
        pushed = pushed or np.any(engine.tissue.moved < n)
    assert pushed
    # below its top face, only its springs can have moved the lower block: it woke up
    lower = model.rest_positions[:n]
    inner = lower[:, 2] < TOP - 0.001
    assert np.abs(engine.positions[:n][inner] - lower[inner]).max() > 1e-4


def liver_and_gallbladder():
    """A liver-like block (bottom fixed) with a gallbladder-like block resting on it, 1 mm apart,
    joined by contact-only repulsive springs."""
    liver, liver_tets = box_tetmesh(np.array([0.04, 0.04, 0.02]), 0.004)
    gall, gall_tets = box_tetmesh(np.array([0.024, 0.024, 0.012]), 0.004,
                                  center=np.array([0.0, 0.0, TOP + 0.001 + 0.006]))
    parts = [OrganPart('liver', liver, liver_tets, Material(5e3, 1060, 0.3, 0.1),
                       fixed=liver[:, 2] <= -0.0099),
             OrganPart('gallbladder', gall, gall_tets, Material(2e4, 1030, 0.3, 0.1))]
    interface = InterfaceInfo(('gallbladder', 'liver'), capture_distance=0.002, stiffness=200.0,
                              damping_ratio=0.5, bending_ratio=0.0, attached=False)
    return assemble_model(parts, [interface], [], 'scene', np.array([0.0, 0.0, -9.8]))


def kernel_signatures() -> dict[str, int]:
    """The number of compiled signatures of every numba kernel of the physics core."""
    counts = {}
    for info in pkgutil.iter_modules(soft_tissue_sim.__path__):
        module = importlib.import_module(f'soft_tissue_sim.{info.name}')
        for name, value in vars(module).items():
            if isinstance(value, numba.core.registry.CPUDispatcher):
                counts[f'{value.__module__}.{name}'] = len(value.signatures)
    return counts


@pytest.mark.parametrize('integrator, tool', [
    ('implicit', SphereTool(RADIUS)), ('explicit', CapsuleTool(RADIUS, 0.02)),
    ('implicit', MeshTool(trimesh.creation.icosphere(2, RADIUS).vertices,
                          trimesh.creation.icosphere(2, RADIUS).faces))])
def test_no_kernel_compiles_after_the_engine_is_built(integrator, tool):
    # a compilation holds the GIL for up to seconds: in the simulator, the poses would go
    # unanswered meanwhile
    dt = 1e-4 if integrator == 'explicit' else 1e-3      # within the explicit step limit
    engine = Engine(liver_and_gallbladder(), tool, integrator, dt=dt)
    built = kernel_signatures()
    poses = [Pose([0.0, 0.0, 0.5])] + press_slide_retract(600) + [Pose([0.0, 0.0, 0.5])]
    # then down through the gallbladder into the liver, tilted
    poses += [Pose([0.0, 0.0, TOP + 0.013 + RADIUS - 0.006 * k / 200], [0.1, 0.0, 0.0, 1.0])
              for k in range(200)]
    for pose in poses:
        engine.step(pose)
        engine.contact_model().wrench_at(pose.position + 1e-4)
    engine.reset()
    engine.step(poses[0])
    assert engine.tissue.builds > 1                  # the push-out's lists were rebuilt
    assert kernel_signatures() == built


def test_gallbladder_pressed_into_liver_moves_it_without_interpenetration():
    model = liver_and_gallbladder()
    assert len(model.interface_pairs) == 49
    engine = Engine(model, SphereTool(RADIUS))
    liver = model.organ_slice('particle', model.organ_index('liver'))
    gall = model.organ_index('gallbladder')
    liver_surface = model.surface_triangles[model.organ_slice('triangle', 0)]
    gall_surface = np.unique(model.surface_triangles[model.organ_slice('triangle', gall)])
    top = TOP + 0.013
    deepest = -np.inf
    for k in range(900):
        result = engine.step(Pose([0.003 * np.sin(0.005 * k), 0.0,
                                   top + RADIUS - 0.004 * min(1.0, k / 400)]))
        if k % 100 == 99:
            liver_mesh = trimesh.Trimesh(engine.positions, liver_surface, process=False)
            depth = trimesh.proximity.signed_distance(liver_mesh, engine.positions[gall_surface])
            deepest = max(deepest, depth.max())          # > 0: inside the liver
    assert result.force[2] > 0.1
    sunk = model.rest_positions[liver, 2] - engine.positions[liver, 2]
    assert sunk.max() > 0.001                             # the liver is pushed down
    assert deepest < 2e-4                                 # no interpenetration beyond 0.2 mm


def test_hanging_block_sags_as_the_elastic_formula_predicts():
    length, youngs_modulus, density = 0.08, 2e4, 1000.0
    x, tets = box_tetmesh(np.array([0.02, 0.02, length]), 0.005)
    top = x[:, 2] >= length / 2 - 1e-9
    part = OrganPart('column', x, tets, Material(youngs_modulus, density, 1.0, 0.0), fixed=top)
    model = assemble_model([part], [], [], 'scene', np.array([0.0, 0.0, -9.8]))
    # backward Euler with a long step relaxes to the static equilibrium
    engine = Engine(model, SphereTool(0.001), dt=0.05, tolerance=1e-8, max_iterations=300)
    for _ in range(60):
        engine.step(Pose([1.0, 1.0, 1.0]))
    bottom = x[:, 2] <= -length / 2 + 1e-9
    sag = np.mean(x[bottom, 2] - engine.positions[bottom, 2])
    formula = density * 9.8 * length ** 2 / (2 * youngs_modulus)   # bar under its own weight
    assert 0.8 < sag / formula < 1.4
    assert np.abs(engine.velocities).max() < 1e-4


@pytest.mark.parametrize('youngs_modulus, dt', [(1e3, 1e-3), (5e3, 2.5e-4)])
def test_sliding_contact_stays_smooth_and_pushing_in_strongly_damped_tissue(youngs_modulus, dt):
    """Critically damped soft tissue (zeta = 1): its damping resists a sliding contact particle
    like a stiffness c / dt, which the sliding sweeps account for. Pressed 4 mm and slid
    sideways, the feedback never pulls the tool in and changes smoothly from step to step."""
    engine = Engine(block(zeta=1.0, beta=0.1, youngs_modulus=youngs_modulus), SphereTool(RADIUS),
                    dt=dt)
    steps = int(round(0.6 / dt))
    forces = []
    for k in range(steps):
        s = k / steps
        forces.append(engine.step(pressing(0.004 * min(1.0, 3 * s),
                                           0.004 * max(0.0, 3 * s - 1.5))).force.copy())
    forces = np.array(forces[steps // 3:])              # pressed in, then sliding
    assert forces[:, 2].min() >= 0.0                    # pushes the tool out, never pulls
    jumps = np.linalg.norm(np.diff(forces, axis=0), axis=1)
    # measured 3.4% and 0.1% of the mean force (8% and 12 times it before the sweeps counted c / dt)
    assert np.percentile(jumps, 99) < 0.05 * np.abs(forces[:, 2]).mean(), (
        np.percentile(jumps, 99), np.abs(forces[:, 2]).mean())


def elastic_step(engine: Engine, model, pose: Pose):
    """One step; returns its result and the elastic part of its feedback force (N): the internal
    forces without the damping term on its contact particles at the state of the force pass."""
    x = engine.positions.copy()
    result = engine.step(pose)
    c = result.contacts
    x[c] = engine.positions[c]
    return result, forces.internal_forces(model, x, np.zeros_like(x))[c].sum(axis=0)


@pytest.mark.parametrize('zeta', [0.0, 1.0])
def test_local_contact_model_is_the_stiffness_of_the_next_step(zeta):
    """K = dF/dx: two identical engines step from the same state with the tool at x and at
    x + h e_k; the elastic parts of their forces differ by K h e_k (the damping term, which
    follows the tool's velocity, is left out of K: with zeta = 1 it triples the difference)."""
    model = block(zeta=zeta, beta=0.1, gravity=(0.0, 0.0, 0.0))
    engines = [Engine(model, SphereTool(0.008)) for _ in range(4)]
    base = Pose([0.0, 0.0, TOP + 0.008 - 0.004])
    for k in range(100):
        pose = Pose([0.0, 0.0, TOP + 0.008 - 0.004 * min(1.0, k / 80)])
        for engine in engines:
            engine.step(pose)
    local = engines[0].contact_model()
    jacobian = local.jacobian
    assert np.allclose(jacobian, jacobian.T)
    assert np.linalg.eigvalsh(jacobian).max() <= 1e-12 * np.abs(jacobian).max()
    assert -jacobian[2, 2] > 10.0                       # N/m: pressing deeper pushes back harder
    h = 2e-6
    reference, reference_force = elastic_step(engines[0], model, base)
    columns = []
    for axis, engine in enumerate(engines[1:]):
        moved, moved_force = elastic_step(engine, model, Pose(base.position + h * np.eye(3)[axis]))
        assert np.array_equal(moved.contacts, reference.contacts)
        columns.append((moved_force - reference_force) / h)
    measured = np.column_stack(columns)
    symmetric = 0.5 * (measured + measured.T)
    assert np.linalg.eigvalsh(symmetric).max() < 0.0     # the passive projection changes nothing
    # the normal stiffness within 5% (the flexural term is linearised in K: a few per cent with
    # beta = 0.1; measured 2.2% undamped, 3.7% at zeta = 1, where the sliding's damping, left
    # out of K, shows), the lateral terms within 10% of it (K leaves out the sphere's
    # curvature, which turns the normals as it moves sideways: measured 9.0% and 4.5%)
    scale = np.abs(jacobian).max()
    assert abs(symmetric[2, 2] - jacobian[2, 2]) < 0.05 * scale
    assert np.abs(symmetric - jacobian).max() < 0.1 * scale


def test_local_contact_model_is_continuous_and_never_pulls():
    engine = Engine(block(), SphereTool(RADIUS))
    for k in range(200):
        engine.step(pressing(0.004 * min(1.0, k / 100)))
    local = engine.contact_model()
    assert np.array_equal(local.force_at(local.position), local.force)
    path = local.position + np.linspace(-0.01, 0.03, 4001)[:, None] * np.array([0.2, 0.1, 1.0])
    rendered = np.array([local.force_at(p) for p in path])
    steps = np.linalg.norm(np.diff(rendered, axis=0), axis=1)
    lipschitz = np.abs(np.linalg.eigvalsh(local.jacobian)).max() * np.linalg.norm(path[1] - path[0])
    assert steps.max() <= 1.0001 * lipschitz            # continuous: no jump anywhere
    assert np.all(rendered @ local.force >= -1e-15)     # never pulls the tool into the tissue
    size = np.linalg.norm(rendered, axis=1)
    cosine = rendered[size > 0] @ local.force / (size[size > 0] * np.linalg.norm(local.force))
    assert np.all(cosine >= np.cos(np.radians(RENDER_CONE_DEGREES)) - 1e-12)  # within the cone
    assert not size[-1000:].any()                       # withdrawn: nothing rendered
    np.testing.assert_array_equal(local.wrench_at(local.position),
                                  np.concatenate([local.force, local.torque]))
    assert not local.wrench_at(path[-1]).any()          # the torque vanishes with the force


def test_a_model_fixed_everywhere_builds_and_steps():
    # no particle the tool can move (anchors over the whole organ): the warm-up has no contact
    # step to make, and the tool feels nothing
    model = block(youngs_modulus=1e3)
    model = dataclasses.replace(model, fixed=np.ones(model.n_particles, bool))
    engine = Engine(model, SphereTool(RADIUS))
    assert len(engine.contact.candidates) == 0
    result = engine.step(pressing(0.004))
    assert not result.force.any() and len(result.contacts) == 0
    assert np.array_equal(engine.positions, model.rest_positions)


def test_engine_refuses_bad_parameters():
    with pytest.raises(EngineConfigError, match='integrator'):
        Engine(block(), SphereTool(RADIUS), 'rk4')
    with pytest.raises(InputError, match='dt'):
        Engine(block(), SphereTool(RADIUS), dt=0.0)
