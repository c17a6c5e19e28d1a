"""Hertz contact: a rigid sphere pressed into a block whose bottom is fixed.

F = (4/3) E / (1 - nu^2) sqrt(R) delta^1.5 with nu = 1/4 (the Poisson ratio of a Lloyd spring
network), bending off. The block is a gmsh Delaunay mesh graded from 2.2 mm edges at the contact
to about 10 mm at the far boundary, and the engine's backward Euler with a long step (0.05 s)
walks through quasi-static equilibria as the sphere goes down in 0.5 mm increments (0.1 mm
increments give the same forces within 1.5%).
"""
import gmsh
import numpy as np
import pytest

from soft_tissue_sim import forces
from soft_tissue_sim.assembly import OrganPart, assemble_model
from soft_tissue_sim.engine import Engine
from soft_tissue_sim.model import Material
from soft_tissue_sim.springs import POISSON_RATIO, tet_edges
from soft_tissue_sim.tetmesh import compact, orient
from soft_tissue_sim.tools import Pose, SphereTool

RADIUS = 0.01
HALF, DEPTH = 0.04, 0.04                       # block 80 x 80 x 40 mm, top face at z = 0
DEPTHS = RADIUS * np.array([0.1, 0.2, 0.3, 0.4])


def graded_block(fine: float = 0.0017, growth: float = 0.12, core: float = 0.012):
    """Tet mesh of the block: target edge ``fine`` within ``core`` of the contact point (the
    origin, a mesh node), growing by ``growth`` per metre beyond."""
    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.option.setNumber('General.Terminal', 0)
        gmsh.option.setNumber('General.NumThreads', 1)
        gmsh.model.add('block')
        gmsh.model.occ.addBox(-HALF, -HALF, -DEPTH, 2 * HALF, 2 * HALF, DEPTH)
        point = gmsh.model.occ.addPoint(0.0, 0.0, 0.0)
        gmsh.model.occ.synchronize()
        top = [tag for _, tag in gmsh.model.getEntities(2)
               if abs(gmsh.model.occ.getCenterOfMass(2, tag)[2]) < 1e-12]
        gmsh.model.mesh.embed(0, [point], 2, top[0])
        size = gmsh.model.mesh.field.add('MathEval')
        gmsh.model.mesh.field.setString(
            size, 'F', f'{fine} + {growth} * Max(0, Sqrt(x * x + y * y + z * z) - {core})')
        gmsh.model.mesh.field.setAsBackgroundMesh(size)
        for option in ('Mesh.MeshSizeExtendFromBoundary', 'Mesh.MeshSizeFromPoints',
                       'Mesh.MeshSizeFromCurvature'):
            gmsh.option.setNumber(option, 0)
        gmsh.option.setNumber('Mesh.Algorithm3D', 1)
        gmsh.option.setNumber('Mesh.Optimize', 1)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        _, nodes = gmsh.model.mesh.getElementsByType(4)
    finally:
        gmsh.finalize()
    lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lookup[tags.astype(np.int64)] = np.arange(len(tags))
    x, tets = compact(coords.reshape(-1, 3), lookup[nodes.astype(np.int64)].reshape(-1, 4))
    return x, orient(x, tets)


@pytest.fixture(scope='module')
def mesh():
    x, tets = graded_block()
    edges, _ = tet_edges(tets)
    middle = 0.5 * (x[edges[:, 0]] + x[edges[:, 1]])
    near = np.linalg.norm(middle, axis=1) < np.sqrt(RADIUS * DEPTHS[-1])  # the contact radius
    length = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)[near]
    # edges near the contact: 2.2 mm on average, 95% of them at most 3 mm (Delaunay meshes
    # spread; a mesh fine enough for all of them to be below 3 mm, 2 mm on average, crushes
    # tets under the sphere at 0.4 R: a spring network has no volume resistance)
    assert length.mean() <= 0.0025 and np.percentile(length, 95) <= 0.003
    return x, tets


def indent(mesh, youngs_modulus: float, beta: float = 0.0):
    """Equilibrium feedback force at each depth, and the reaction of the fixed bottom there."""
    x, tets = mesh
    part = OrganPart('block', x, tets, Material(youngs_modulus, 1000.0, 1.0, beta),
                     fixed=x[:, 2] <= -DEPTH + 1e-9)
    model = assemble_model([part], [], [], 'scene', np.zeros(3))
    engine = Engine(model, SphereTool(RADIUS), dt=0.05, tolerance=1e-6, velocity_tolerance=1e-7,
                    max_iterations=500)
    depth, results = 0.0, []
    for target in DEPTHS:
        while depth < target - 1e-12:
            depth = min(target, depth + 0.0005)
            for _ in range(3):
                engine.step(Pose([0.0, 0.0, RADIUS - depth]))
        for _ in range(15):
            result = engine.step(Pose([0.0, 0.0, RADIUS - depth]))
        assert np.abs(engine.velocities).max() < 1e-4   # at rest
        f = forces.internal_forces(model, engine.positions, engine.velocities)
        results.append((result.force.copy(), -f[model.fixed].sum(axis=0)))
    return results


def hertz(youngs_modulus: float, depth: np.ndarray) -> np.ndarray:
    return 4.0 / 3.0 * youngs_modulus / (1 - POISSON_RATIO ** 2) * np.sqrt(RADIUS) * depth ** 1.5


def test_sphere_indentation_follows_hertz(mesh):
    youngs_modulus = 5e3
    results = indent(mesh, youngs_modulus)
    force = np.array([f for f, _ in results])
    ratio = force[:, 2] / hertz(youngs_modulus, DEPTHS)
    assert np.all((0.8 <= ratio) & (ratio <= 1.35)), ratio        # measured 1.29, 1.15, 1.06, 0.96
    # log-log slope up to 0.3 R (measured 1.32). At 0.4 R the spring network, which has no volume
    # resistance, starts to crush tets under the sphere (8 of them invert) and the force falls
    # below the trend: the slope up to 0.4 R is 1.29.
    slope = np.polyfit(np.log(DEPTHS[:3]), np.log(force[:3, 2]), 1)[0]
    assert abs(slope - 1.5) <= 0.2, slope
    assert np.abs(force[:, :2]).max() < 0.05 * force[:, 2].max()    # straight down, no shear
    # at equilibrium the tool's force is what the fixed bottom holds
    for f, reaction in results:
        assert np.allclose(f, reaction, rtol=0.01, atol=1e-3 * f[2])


def test_doubling_youngs_modulus_doubles_the_force(mesh):
    soft, stiff = indent(mesh, 4e3), indent(mesh, 8e3)
    for (f_soft, _), (f_stiff, _) in zip(soft, stiff):
        assert f_stiff[2] / f_soft[2] == pytest.approx(2.0, rel=0.01)


def test_bending_stiffens_indentation_as_documented(mesh):
    """soft_tissue_sim.forces states an indentation modulus of about E (1 + 4 beta)."""
    plain = np.array([f[2] for f, _ in indent(mesh, 5e3)])
    bending = np.array([f[2] for f, _ in indent(mesh, 5e3, beta=0.1)])
    assert np.all((1.25 < bending / plain) & (bending / plain < 1.55))      # measured 1.37-1.42
