"""Forces of the mass-spring model against an independent implementation and conservation laws."""
import math

import numpy as np
import pytest

from soft_tissue_sim.building.assembly import OrganPart, assemble_model
from soft_tissue_sim.building.creation import box_tetmesh
from soft_tissue_sim.building.model import InterfaceInfo, Material
from soft_tissue_sim.physics import forces


def two_blocks(beta: float = 0.3, attached: bool = False, gap: float = 0.001):
    """A 'liver' block with a smaller 'gallbladder' block on top, joined by interface springs."""
    lower, lower_tets = box_tetmesh(np.array([0.03, 0.03, 0.015]), 0.005)
    upper, upper_tets = box_tetmesh(np.array([0.02, 0.02, 0.01]), 0.005,
                                    center=np.array([0.0, 0.0, 0.0075 + 0.005 + gap]))
    parts = [OrganPart('liver', lower, lower_tets, Material(5e3, 1060, 0.2, beta)),
             OrganPart('gallbladder', upper, upper_tets, Material(2e4, 1030, 0.2, beta))]
    interface = InterfaceInfo(('gallbladder', 'liver'), capture_distance=0.002, stiffness=200.0,
                              damping_ratio=0.5, bending_ratio=beta, attached=attached)
    return assemble_model(parts, [interface], [], 'scene', np.array([0.0, 0.0, -9.8]))


def reference_forces(model, x, v):
    """The spring forces of the mass-spring model written out spring by spring, with math.atan2
    (contact-only interface springs as refined in soft_tissue_sim.physics.forces)."""
    net = forces.spring_network(model)
    f = np.zeros_like(x)
    for e in range(net.n_springs):
        i, j = net.first[e], net.second[e]
        r = x[j] - x[i]
        length = np.linalg.norm(r)
        d = r / length
        d0 = net.rest_direction[:, e]
        if net.one_sided[e]:    # contact-only: along the rest normal d0, while compressed
            separation = np.dot(r, d0)
            if separation >= net.rest_length[e]:
                continue
            structural = net.stiffness[e] * (separation - net.rest_length[e]) * d0
            damping = net.damping[e] * np.dot(v[j] - v[i], d0) * d0
        else:
            structural = net.stiffness[e] * (length - net.rest_length[e]) * d
            damping = net.damping[e] * np.dot(v[j] - v[i], d) * d
        bending = np.zeros(3)
        cross = np.linalg.norm(np.cross(d, d0))
        if cross > 1e-12:
            theta = math.atan2(cross, np.dot(d, d0))
            b = d0 - np.dot(d0, d) * d
            bending = -net.bending[e] * theta * b / np.linalg.norm(b)
        f[i] += structural + damping + bending
        f[j] -= structural + damping + bending
    return f


def perturbed_state(model, seed=0, scale=0.0015):
    rng = np.random.default_rng(seed)
    x = model.rest_positions + rng.normal(0.0, scale, model.rest_positions.shape)
    v = rng.normal(0.0, 0.05, x.shape)
    return x, v


@pytest.mark.parametrize('attached', [False, True])
def test_kernel_matches_the_model_formulas(attached):
    model = two_blocks(attached=attached)
    x, v = perturbed_state(model)
    # pull the gallbladder up so that some contact-only interface springs are stretched
    upper = model.organ_slice('particle', model.organ_index('gallbladder'))
    x[upper, 2] += np.linspace(-0.0015, 0.0015, upper.stop - upper.start)
    f = forces.internal_forces(model, x, v)
    expected = reference_forces(model, x, v)
    assert np.allclose(f, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize('beta', [0.0, 0.3])
def test_forces_vanish_exactly_at_rest(beta):
    """The rest state is an exact fixed point (the engine's rest fast path relies on it)."""
    model = two_blocks(beta=beta, attached=True)
    x = model.rest_positions.copy()
    assert np.array_equal(forces.internal_forces(model, x, np.zeros_like(x)), np.zeros_like(x))


def test_contact_only_interface_springs_push_but_do_not_pull():
    model = two_blocks(beta=0.0, attached=False)
    x = model.rest_positions.copy()
    upper = model.organ_slice('particle', model.organ_index('gallbladder'))
    v = np.zeros_like(x)
    x[upper, 2] += 0.0005       # organs pulled apart: the interface transmits nothing
    assert np.abs(forces.internal_forces(model, x, v)).max() < 1e-12
    x[upper, 2] -= 0.001        # pressed together: the gallbladder is pushed up
    f = forces.internal_forces(model, x, v)
    assert f[upper, 2].sum() > 0.0
    attached = two_blocks(beta=0.0, attached=True)
    x[upper, 2] += 0.001        # attached organs pulled apart: pulled back together
    f = forces.internal_forces(attached, x, v)
    assert f[upper, 2].sum() < 0.0


def test_internal_forces_conserve_linear_momentum():
    model = two_blocks(attached=True)
    x, v = perturbed_state(model, seed=3)
    f = forces.internal_forces(model, x, v)
    assert np.abs(f.sum(axis=0)).max() < 1e-12 * np.abs(f).sum()


def test_central_terms_conserve_angular_momentum_and_bending_does_not():
    x0 = None
    torques = {}
    for beta in (0.0, 0.5):
        model = two_blocks(beta=beta, attached=True)
        x, v = perturbed_state(model, seed=4)
        f = forces.internal_forces(model, x, v)
        torques[beta] = np.cross(x, f).sum(axis=0)
        scale = np.abs(np.cross(x, f)).sum()
        x0 = scale
        if beta == 0.0:
            assert np.abs(torques[beta]).max() < 1e-12 * scale
    assert np.abs(torques[0.5]).max() > 1e-6 * x0


def test_rigid_motion_is_force_free_and_bending_resists_rotation():
    angle = 0.2
    axis = np.array([0.0, 0.0, 1.0])
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0.0],
                         [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    omega = 3.0 * axis
    for beta in (0.0, 0.5):
        model = two_blocks(beta=beta, attached=True)
        x = model.rest_positions @ rotation.T + np.array([0.01, -0.02, 0.005])
        v = np.cross(omega, x) + np.array([0.1, 0.0, 0.0])  # rigid rotation + translation
        f = forces.internal_forces(model, x, v)
        scale = model.spring_stiffness.max() * 0.005
        if beta == 0.0:
            assert np.abs(f).max() < 1e-9 * scale
        else:
            centre = x.mean(axis=0)
            torque = np.cross(x - centre, f).sum(axis=0)
            assert torque @ axis < 0.0                # turns the body back toward its rest pose
            assert np.abs(f.sum(axis=0)).max() < 1e-12 * np.abs(f).sum()


def test_polynomial_angle_over_sine_accuracy():
    angle = np.linspace(1e-6, math.pi - 1e-6, 4001)
    got = np.array([forces._angle_over_sine(math.cos(a / 2)) for a in angle])
    assert np.abs(got / (angle / np.sin(angle)) - 1.0).max() < 1e-10
    assert forces._angle_over_sine(1.0) == pytest.approx(1.0, rel=1e-10)
    up_to_90 = angle[angle <= math.pi / 2]
    got = np.array([forces._theta_over_sine(1.0 - math.cos(a)) for a in up_to_90])
    assert np.abs(got / (up_to_90 / np.sin(up_to_90)) - 1.0).max() < 1e-11
    assert forces._theta_over_sine(0.0) == pytest.approx(1.0, rel=1e-11)


def test_springs_turned_beyond_90_degrees_get_the_exact_flexural_force():
    """The vectorised passes compute the flexural term for turns up to 90 degrees and go over
    the springs turned further again: every pass matches the reference on a state with both."""
    model = two_blocks(attached=True)
    x, v = perturbed_state(model, seed=3, scale=0.004)
    net = forces.spring_network(model)
    r = x[net.second] - x[net.first]
    turn = np.einsum('ij,ij->i', r / np.linalg.norm(r, axis=1)[:, None], net.rest_direction.T)
    assert (turn < 0.0).sum() >= 10 and (turn > 0.5).sum() >= 10      # beyond and within 90 deg
    expected = reference_forces(model, x, v)
    scale = np.abs(expected).max()
    assert np.allclose(forces.internal_forces(model, x, v), expected, rtol=1e-9,
                       atol=1e-9 * scale)
    field = forces.ForceField(net)
    field.spring_system(x, 1e-3)         # the implicit integrator's pass: no damping term
    elastic = np.zeros_like(x)
    forces.gather_springs(net.row_start, net.second, field.per_spring[:3].copy(), elastic)
    static = reference_forces(model, x, np.zeros_like(v))
    assert np.allclose(elastic, static, rtol=1e-9, atol=1e-9 * np.abs(static).max())
    some = np.arange(0, model.n_particles, 7)
    single = np.zeros((len(some), 3))
    forces.particle_forces(x, v, some, net.arrays, single)
    assert np.allclose(single, expected[some], rtol=1e-9, atol=1e-9 * scale)


def test_elastic_energy_is_the_potential_of_the_structural_force():
    model = two_blocks(beta=0.0, attached=True)
    net = forces.spring_network(model)
    x, _ = perturbed_state(model, seed=5)
    f = forces.internal_forces(model, x, np.zeros_like(x))
    rng = np.random.default_rng(6)
    for particle in rng.choice(model.n_particles, 5, replace=False):
        for axis in range(3):
            h = 1e-7
            xp, xm = x.copy(), x.copy()
            xp[particle, axis] += h
            xm[particle, axis] -= h
            derivative = (forces.elastic_energy(net, xp) - forces.elastic_energy(net, xm)) / (2 * h)
            assert derivative == pytest.approx(-f[particle, axis], rel=1e-5, abs=1e-9)


def test_gravity_is_weight():
    model = two_blocks()
    g = forces.gravity_forces(model)
    assert np.allclose(g.sum(axis=0), model.masses.sum() * model.gravity)
    assert np.allclose(g[:, :2], 0.0)
