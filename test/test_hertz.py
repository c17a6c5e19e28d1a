"""Hertz contact: a rigid sphere pressed into a block whose bottom is fixed.

F = (4/3) E / (1 - nu^2) sqrt(R) delta^1.5 with nu = 1/4 (the Poisson ratio of a Lloyd spring
network), bending off, R = 10 mm, depths 0.1-0.4 R, block 80 x 80 x 40 mm (12.6 contact radii
sqrt(R delta) wide and 6.3 thick at 0.4 R; the fixed bottom of a layer this thick stiffens a linear
continuum by about 7% at 0.1 R and 15% at 0.4 R, Dimitriadis et al. 2002). The block is a gmsh
Delaunay mesh graded from 1.5 mm target size at the contact (every edge within the contact
radius at most 3 mm, 2 mm on average) to 4.9 mm at the middle of the sides and the bottom and
8.4 mm at the far corners, and the engine's
backward Euler with a long step (0.05 s) walks through quasi-static equilibria as the sphere
goes down in 0.5 mm increments, holding 40 steps at each depth while the contact particles slide
on the sphere to tangential equilibrium (frictionless contact).

Before the contact particles slid (soft_tissue_sim/physics/engine.py, step 2), the contact
dragged the surface outward and tets under the sphere inverted at 0.4 R, where a spring network, which has
no volume term, is near its limit of stability under compression; with the sliding some meshes
of this size (a target of 1.4 or 1.7 mm) still invert a few dozen tets at 0.4 R, and the force
falls below the trend. This mesh keeps every tet upright (asserted).
"""
import gmsh
import numpy as np
import pytest

from soft_tissue_sim.building.assembly import OrganPart, assemble_model
from soft_tissue_sim.building.model import Material
from soft_tissue_sim.building.springs import POISSON_RATIO, tet_edges, tet_volumes
from soft_tissue_sim.building.tetmesh import compact, orient
from soft_tissue_sim.geometry.tools import Pose, SphereTool
from soft_tissue_sim.physics import forces
from soft_tissue_sim.physics.engine import Engine

RADIUS = 0.01
HALF, DEPTH = 0.04, 0.04                       # block 80 x 80 x 40 mm, top face at z = 0
DEPTHS = RADIUS * np.array([0.1, 0.2, 0.3, 0.4])


def graded_block(fine: float = 0.0015, growth: float = 0.12, core: float = 0.012):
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
    assert length.max() <= 0.003 and length.mean() <= 0.002      # measured 2.91 mm, 1.95 mm
    return x, tets


def indent(mesh, youngs_modulus: float, beta: float = 0.0):
    """At each depth: the equilibrium feedback force, the reaction of the fixed bottom, and the
    number of inverted tets."""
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
        for _ in range(40):
            result = engine.step(Pose([0.0, 0.0, RADIUS - depth]))
        assert np.abs(engine.velocities).max() < 1e-4   # at rest
        f = forces.internal_forces(model, engine.positions, engine.velocities)
        inverted = int(np.count_nonzero(tet_volumes(engine.positions, tets) <= 0.0))
        results.append((result.force.copy(), -f[model.fixed].sum(axis=0), inverted))
    return results


def hertz(youngs_modulus: float, depth: np.ndarray) -> np.ndarray:
    return 4.0 / 3.0 * youngs_modulus / (1 - POISSON_RATIO ** 2) * np.sqrt(RADIUS) * depth ** 1.5


def test_sphere_indentation_follows_hertz(mesh):
    youngs_modulus = 5e3
    results = indent(mesh, youngs_modulus)
    force = np.array([f for f, _, _ in results])
    ratio = force[:, 2] / hertz(youngs_modulus, DEPTHS)
    assert np.all((0.8 <= ratio) & (ratio <= 1.35)), ratio        # measured 1.17, 1.12, 1.10, 1.06
    slope = np.polyfit(np.log(DEPTHS), np.log(force[:, 2]), 1)[0]
    assert abs(slope - 1.5) <= 0.2, slope                          # measured 1.43
    assert [n for _, _, n in results] == [0, 0, 0, 0]               # no tet turned inside out
    assert np.abs(force[:, :2]).max() < 0.05 * force[:, 2].max()    # straight down, no shear
    # at equilibrium the tool's force is what the fixed bottom holds
    for f, reaction, _ in results:
        assert np.allclose(f, reaction, rtol=0.01, atol=1e-3 * f[2])


def test_doubling_youngs_modulus_doubles_the_force(mesh):
    soft, stiff = indent(mesh, 4e3), indent(mesh, 8e3)
    for (f_soft, _, _), (f_stiff, _, _) in zip(soft, stiff):
        assert f_stiff[2] / f_soft[2] == pytest.approx(2.0, rel=0.01)


def test_bending_stiffens_indentation_as_documented(mesh):
    """soft_tissue_sim.physics.forces states an indentation modulus of about E (1 + 4 beta)."""
    plain = np.array([f[2] for f, _, _ in indent(mesh, 5e3)])
    bending = np.array([f[2] for f, _, _ in indent(mesh, 5e3, beta=0.1)])
    assert np.all((1.25 < bending / plain) & (bending / plain < 1.55))      # measured 1.40-1.43
