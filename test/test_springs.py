"""Spring constants (Lloyd, Szekely and Harders 2007) against hand-computed values, and the
model file format."""
import numpy as np
import pytest

from soft_tissue_sim.building import springs
from soft_tissue_sim.building.creation import block_model, box_tetmesh
from soft_tissue_sim.building.model import Material, ModelFormatError, load
from soft_tissue_sim.building.tetmesh import boundary_triangles, orient

MATERIAL = Material(youngs_modulus=1e4, density=1000.0, damping_ratio=0.3, bending_ratio=0.1)


def regular_tet(edge: float) -> tuple[np.ndarray, np.ndarray]:
    positions = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    positions *= edge / np.linalg.norm(positions[0] - positions[1])
    return positions, orient(positions, np.array([[0, 1, 2, 3]]))


def test_lloyd_stiffness_of_a_regular_tetrahedron():
    edge, modulus = 0.01, 5e3
    positions, tets = regular_tet(edge)
    volumes = springs.tet_volumes(positions, tets)
    assert volumes[0] == pytest.approx(edge ** 3 / (6 * np.sqrt(2)))
    assert springs.equivalent_edge_length(volumes)[0] == pytest.approx(edge)
    edges, inverse = springs.tet_edges(tets)
    k = springs.lloyd_stiffness(volumes, inverse, len(edges), modulus)
    assert len(edges) == 6
    np.testing.assert_allclose(k, 2 * np.sqrt(2) / 25 * modulus * edge)


def test_stiffness_sums_over_the_tets_sharing_an_edge():
    positions, tets = box_tetmesh([0.01, 0.01, 0.01], 0.01)  # one cube, 6 Kuhn tets
    volumes = springs.tet_volumes(positions, tets)
    edges, inverse = springs.tet_edges(tets)
    assert len(edges) == 19  # 12 cube edges, 6 face diagonals, 1 body diagonal
    k = springs.lloyd_stiffness(volumes, inverse, len(edges), 1e4)
    per_tet = 2 * np.sqrt(2) / 25 * 1e4 * springs.equivalent_edge_length(volumes)[0]
    diagonal = np.flatnonzero((edges[:, 0] == 0) & (edges[:, 1] == 7))
    assert k[diagonal] == pytest.approx(6 * per_tet)  # the main diagonal is in all six tets


def test_total_mass_is_density_times_volume():
    model = block_model([0.06, 0.04, 0.03], 0.005, MATERIAL)
    assert model.masses.sum() == pytest.approx(1000.0 * 0.06 * 0.04 * 0.03, rel=1e-12)
    assert np.all(model.masses > 0)


def test_damping_and_bending_constants():
    model = block_model([0.02, 0.02, 0.02], 0.01, MATERIAL)
    i, j = model.springs[:, 0], model.springs[:, 1]
    mu = model.masses[i] * model.masses[j] / (model.masses[i] + model.masses[j])
    np.testing.assert_allclose(model.spring_damping,
                               0.3 * 2 * np.sqrt(model.spring_stiffness * mu))
    rest = np.linalg.norm(model.rest_positions[j] - model.rest_positions[i], axis=1)
    np.testing.assert_allclose(model.spring_bending, 0.1 * model.spring_stiffness * rest)


def test_boundary_is_closed_and_outward():
    import trimesh
    positions, tets = box_tetmesh([0.03, 0.02, 0.01], 0.005)
    surface = trimesh.Trimesh(positions, boundary_triangles(tets), process=False)
    assert surface.is_watertight
    assert surface.volume == pytest.approx(0.03 * 0.02 * 0.01)


def test_model_file_round_trip_and_refusals(tmp_path):
    model = block_model([0.02, 0.02, 0.02], 0.01, MATERIAL, fixed_below=-0.01)
    path = tmp_path / 'block.npz'
    digest = model.save(path)
    again = load(path)
    assert again.hash == digest == model.hash
    np.testing.assert_array_equal(again.fixed, model.fixed)
    assert not list(tmp_path.glob('*.tmp'))

    truncated = tmp_path / 'truncated.npz'
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ModelFormatError, match='not a haptic_anatomy model'):
        load(truncated)

    other = tmp_path / 'other.npz'
    np.savez(other, metadata=np.array('{"format_version": 0}'))
    with pytest.raises(ModelFormatError, match='format version 0'):
        load(other)
    np.savez(other, metadata=np.array('{"format_version": 1}'))   # written before the skin
    with pytest.raises(ModelFormatError, match='format version 1, this software reads version 2; '
                                               'rebuild it'):
        load(other)
    np.savez(other, metadata=np.array('[1, 2]'))             # an AttributeError escaped
    with pytest.raises(ModelFormatError, match='metadata is a JSON list'):
        load(other)
