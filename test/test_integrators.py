"""Integrators: energy behaviour of the explicit scheme, dissipation, the stability matrix, and
results that do not depend on numba's thread count (no parallel kernel) or on the process."""
import importlib
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numba.core.dispatcher import Dispatcher

import soft_tissue_sim
from soft_tissue_sim.building.creation import block_model
from soft_tissue_sim.building.model import Material
from soft_tissue_sim.geometry.tools import Pose, SphereTool
from soft_tissue_sim.physics import forces
from soft_tissue_sim.physics.engine import Engine, EngineConfigError
from soft_tissue_sim.physics.integrators import DEFAULT_INTEGRATOR, INTEGRATORS, explicit_step_limit

EXTENTS = np.array([0.03, 0.03, 0.015])     # a small block: 196 particles, 5 mm edges
EDGE = 0.005
FAR = Pose([1.0, 1.0, 1.0])                 # a tool pose far from the tissue


def free_block(zeta: float, beta: float = 0.0):
    return block_model(EXTENTS, EDGE, Material(1e4, 1000.0, zeta, beta), gravity=(0, 0, 0))


def energies(model, integrator: str, dt: float, duration: float, **options) -> np.ndarray:
    """Kinetic + elastic energy at every step of the free motion from a stretched, rough state."""
    engine = Engine(model, SphereTool(0.005), integrator, dt=dt, **options)
    rng = np.random.default_rng(1)
    engine.positions[:] = model.rest_positions * 1.03 + rng.normal(0, 2e-4, (model.n_particles, 3))
    values = [engine.energy()]
    for _ in range(int(round(duration / dt))):
        engine.step(FAR)
        values.append(engine.energy())
    return np.array(values)


def test_undamped_explicit_motion_conserves_energy_to_first_order_in_dt():
    model = free_block(zeta=0.0)
    errors = []
    for dt in (2e-4, 1e-4):     # the critical step of this mesh is about 1 ms
        e = energies(model, 'explicit', dt, 0.2)
        errors.append(np.abs(e / e[0] - 1.0).max())
        assert abs(e[-1] / e[0] - 1.0) <= errors[-1]          # no drift beyond the oscillation
    assert errors[1] < 0.08
    assert 1.6 < errors[0] / errors[1] < 2.4                  # semi-implicit Euler: O(dt)


def test_a_free_body_falls_at_g_and_a_moving_one_relaxes_as_at_rest_at_the_default_tolerance():
    # the solve's tolerance is relative to the motion seen from the centre of mass: the momentum
    # of the body's own fall or drift must not loosen it (beyond about 1 m/s it stopped the solve
    # before its first iteration, and the block fell at half of g)
    falling = block_model(EXTENTS, EDGE, Material(1e4, 1000.0, 0.1, 0.05), gravity=(0, 0, -9.8))
    engine = Engine(falling, SphereTool(0.005), 'implicit', dt=1e-3, sleep_speed=0.0)
    for _ in range(300):
        engine.step(FAR)
    assert np.average(engine.velocities[:, 2], weights=falling.masses) == \
        pytest.approx(-9.8 * 0.3, rel=1e-4)
    relaxed = []
    for speed in (0.0, 0.5, 2.0):
        model = free_block(0.1, 0.05)
        engine = Engine(model, SphereTool(0.005), 'implicit', dt=1e-3, sleep_speed=0.0)
        engine.positions[:] = model.rest_positions * 1.03
        engine.velocities[:] = [speed, 0.0, 0.0]
        for _ in range(100):
            engine.step(FAR)
        relaxed.append(forces.elastic_energy(engine.network, engine.positions))
    assert relaxed[0] < 1e-4 * forces.elastic_energy(engine.network, model.rest_positions * 1.03)
    assert relaxed[1:] == pytest.approx([relaxed[0]] * 2, rel=1e-3)


@pytest.mark.parametrize('integrator, dt', [('explicit', 1e-4), ('implicit', 1e-3)])
@pytest.mark.parametrize('zeta', [0.0, 0.05, 1.0])
def test_damped_motion_loses_energy_monotonically(integrator, dt, zeta):
    if integrator == 'explicit' and zeta == 0.0:
        pytest.skip('undamped explicit motion conserves energy (test above)')
    options = {'tolerance': 1e-10, 'velocity_tolerance': 0.0} if integrator == 'implicit' else {}
    e = energies(free_block(zeta, beta=0.0), integrator, dt, 0.3, **options)
    assert np.all(np.diff(e) <= 1e-12 * e[0])
    assert e[-1] < 0.05 * e[0]


def test_explicit_step_limit_bounds_the_spectral_radius_from_below():
    """At the limit the linearised step is stable; undamped, at twice the limit it is not."""
    for zeta in (0.0, 0.1, 1.0):
        model = block_model(EXTENTS, EDGE, Material(1e4, 1000.0, zeta, 0.1),
                            fixed_below=-0.0074)
        net = forces.spring_network(model, rigid=model.fixed)
        limit = explicit_step_limit(net, model.masses, model.fixed)
        assert spectral_radius(model, limit) <= 1.0 + 1e-9
        if zeta == 0.0:
            assert spectral_radius(model, 2.0 * limit) > 1.5


def spectral_radius(model, dt: float) -> float:
    """Spectral radius of one explicit step linearised at rest (numpy, independent of the
    kernels): v' = v + dt M^-1 (-K x - C v), x' = x + dt v', fixed particles removed."""
    net = forces.spring_network(model)
    n = model.n_particles
    K, C = np.zeros((3 * n, 3 * n)), np.zeros((3 * n, 3 * n))
    for e in range(net.n_springs):
        d = net.rest_direction[:, e]
        dd = np.outer(d, d)
        blocks = ((K, net.stiffness[e] * dd
                   + net.bending[e] / net.rest_length[e] * (np.eye(3) - dd)),
                  (C, net.damping[e] * dd))
        for matrix, block in blocks:
            for a, sa in ((net.first[e], 1.0), (net.second[e], -1.0)):
                for b, sb in ((net.first[e], 1.0), (net.second[e], -1.0)):
                    matrix[3 * a:3 * a + 3, 3 * b:3 * b + 3] += sa * sb * block
    free = np.repeat(~model.fixed, 3)
    inverse_mass = 1.0 / np.repeat(model.masses, 3)[free]
    mk = inverse_mass[:, None] * K[free][:, free]
    mc = inverse_mass[:, None] * C[free][:, free]
    eye = np.eye(len(mk))
    step = np.block([[eye - dt * dt * mk, dt * (eye - dt * mc)], [-dt * mk, eye - dt * mc]])
    return float(np.abs(np.linalg.eigvals(step)).max())


def probe(t: float) -> Pose:
    """A sphere circling over the block (0.5 Hz) while pressing 3 mm deep (1 Hz)."""
    depth = 0.003 * (0.5 - 0.5 * np.cos(2 * np.pi * t))
    return Pose([0.005 * np.cos(np.pi * t), 0.005 * np.sin(np.pi * t), 0.0125 - depth])


def run_probing(model, integrator: str, duration: float = 10.0, dt: float = 1e-3):
    """Energy every 0.1 s of a probing run; stops early, returning None, if it diverges."""
    engine = Engine(model, SphereTool(0.005), integrator, dt=dt)
    energy = []
    for step in range(int(round(duration / dt))):
        engine.step(probe(step * dt))
        if step % 100 == 99:
            e = engine.energy()
            if not np.isfinite(e) or np.abs(engine.positions - model.rest_positions).max() > 0.1:
                return None
            energy.append(e)
    return np.array(energy)


# The explicit cells at E = 1 kPa with zeta = 0 or 0.1 are stable at dt = 1 ms on this mesh;
# every stiffer or more damped cell is unstable (spectral radius > 1), except E = 10 kPa with
# zeta = 0, which is marginal (dt omega_max close to 2: linearly stable at rest, unstable once the
# tool compresses the tissue). The engine refuses the explicit scheme on all of those (its step
# limit is below 1 ms there) and accepts it on the stable ones.
@pytest.mark.parametrize('integrator', sorted(INTEGRATORS))
@pytest.mark.parametrize('youngs_modulus', [1e3, 1e4, 1e5, 1e6])
@pytest.mark.parametrize('zeta', [0.0, 0.1, 1.0])
def test_stability_matrix(integrator, youngs_modulus, zeta):
    model = block_model(EXTENTS, EDGE, Material(youngs_modulus, 1000.0, zeta, 0.1),
                        fixed_below=-0.0074, gravity=(0.0, 0.0, -9.8))
    if integrator != DEFAULT_INTEGRATOR:
        net = forces.spring_network(model, rigid=model.fixed)
        if explicit_step_limit(net, model.masses, model.fixed) < 1e-3:
            # refused at start: every unstable cell, and the marginal one
            rho = spectral_radius(model, 1e-3)
            assert rho > 1.01 or (youngs_modulus, zeta) == (1e4, 0.0), f'spectral radius {rho:.6f}'
            with pytest.raises(EngineConfigError, match='step limit of the explicit integrator'):
                Engine(model, SphereTool(0.005), integrator, dt=1e-3)
            return
    energy = run_probing(model, integrator)
    if integrator == DEFAULT_INTEGRATOR:
        assert energy is not None, 'the default integrator diverged'
        assert energy[50:].max() <= 1.5 * energy[:50].max()        # bounded, not growing
        return
    rho = spectral_radius(model, 1e-3)
    assert rho < 1.0 + 1e-9, f'spectral radius {rho:.6f} > 1 but the engine accepted dt'
    assert energy is not None, f'spectral radius {rho:.6f} <= 1 but the explicit run diverged'
    # (undamped, the tool may pump some energy in: bounded, not necessarily periodic)
    assert energy[50:].max() <= 10.0 * energy[:50].max()


def probing_run(integrator: str, steps: int = 500) -> np.ndarray:
    """Positions, velocities and feedback forces of a probing run on a small block, stacked."""
    model = block_model(EXTENTS, EDGE, Material(1e3, 1000.0, 0.1, 0.1), fixed_below=-0.0074,
                        gravity=(0.0, 0.0, -9.8))    # stable for both schemes at 1 ms
    engine = Engine(model, SphereTool(0.005), integrator)
    forces_ = np.array([engine.step(probe(k * 1e-3)).force for k in range(steps)])
    assert np.abs(forces_).max() > 0.005                # N: the tool pressed the tissue
    return np.concatenate([engine.positions, engine.velocities, forces_])


def test_no_kernel_is_parallel():
    """Results do not depend on numba's thread count because no kernel runs on several threads:
    every numba kernel of the package is compiled without ``parallel`` (sums in a fixed order)."""
    kernels = {}
    for info in pkgutil.walk_packages(soft_tissue_sim.__path__, 'soft_tissue_sim.'):
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.__module__ == info.name:
                kernels[f'{info.name}.{name}'] = value
    assert 'soft_tissue_sim.physics.forces.gather_springs' in kernels
    assert [name for name, kernel in kernels.items() if kernel.targetoptions.get('parallel')] == []


def test_other_processes_reproduce_a_run_bit_for_bit_compiled_afresh_or_from_the_cache(tmp_path):
    """A recording made here re-simulates bit-identically in another process (replay): one with
    one numba thread that compiles the kernels afresh (an empty cache), and one that loads them
    from that cache (numba's cached code must be the code it compiled: no fastmath)."""
    here = probing_run(DEFAULT_INTEGRATOR)
    code = ('import importlib.util, sys, numpy; sys.path.insert(0, sys.argv[1]); '
            'spec = importlib.util.spec_from_file_location("probe", sys.argv[2]); '
            'test = importlib.util.module_from_spec(spec); spec.loader.exec_module(test); '
            'numpy.save(sys.argv[3], test.probing_run(test.DEFAULT_INTEGRATOR))')
    path = Path(__file__).resolve()
    env = {**os.environ, 'NUMBA_NUM_THREADS': '1', 'NUMBA_CACHE_DIR': str(tmp_path / 'numba')}
    for run in ('fresh', 'cached'):
        out = tmp_path / f'{run}.npy'
        subprocess.run([sys.executable, '-c', code, str(path.parents[1]), str(path), str(out)],
                       check=True, timeout=300, env=env)
        assert np.array_equal(np.load(out), here), run
