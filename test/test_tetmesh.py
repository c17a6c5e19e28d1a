"""Tet meshes: unreadable files, meshes that are not one solid, and gmsh's work bounded."""
import math
import re

import meshio
import numpy as np
import pytest
import trimesh

from soft_tissue_sim.building import tetmesh
from soft_tissue_sim.building.creation import box_tetmesh
from soft_tissue_sim.building.tetmesh import TetMeshError


def _box(center=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A 4 cm box of 1 cm Kuhn cubes: positions (n, 3) m, tets (m, 4)."""
    return box_tetmesh(np.full(3, 0.04), 0.01, center=np.asarray(center, dtype=float))


def _merged(*meshes) -> tuple[np.ndarray, np.ndarray]:
    """Meshes joined into one vertex list, coincident vertices merged (shared by both)."""
    positions = np.vstack([p for p, _ in meshes])
    offsets = np.cumsum([0] + [len(p) for p, _ in meshes[:-1]])
    tets = np.vstack([t + o for (_, t), o in zip(meshes, offsets)])
    unique, inverse = np.unique(np.round(positions, 9), axis=0, return_inverse=True)
    return unique, inverse.reshape(-1)[tets]


@pytest.mark.parametrize('name', ['empty.vtk', 'garbage.vtu', 'truncated.vtk', 'truncated.vtu'])
def test_an_unreadable_vtk_or_vtu_file_is_an_input_error_naming_it(tmp_path, capsys, name):
    path = tmp_path / name
    if name.startswith('truncated'):
        positions, tets = _box()
        meshio.write(path, meshio.Mesh(positions, [('tetra', tets)]))
        path.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2])
    else:
        path.write_bytes(b'' if name == 'empty.vtk' else b'garbage!')
    # meshio ends the process (sys.exit) on a file none of its readers takes
    with pytest.raises(TetMeshError, match=f'^{re.escape(str(path))}: meshio cannot read it'):
        tetmesh.read(path)
    assert capsys.readouterr().out == ''  # nothing printed where --json output goes


TWO_PARTS = r'the tetrahedra form 2 separate parts \(384, 384 tets\) joined by no shared face'


@pytest.mark.parametrize('make, message', [
    (lambda: (_box()[0], np.vstack([_box()[1], _box()[1][[3, 7, 7]]])),
     r'3 tetrahedra repeat another one \(the same 4 vertices: tets 3 and 384\)'),
    (lambda: _merged(_box(), _box((0.005, 0.0, 0.0))), TWO_PARTS),  # overlapping copies
    (lambda: _merged(_box(), _box((0.3, 0.0, 0.0))), TWO_PARTS),  # disconnected copies
    # two boxes with one corner vertex in common: connected by one particle, not as a solid
    (lambda: _merged(_box(), _box((0.04, 0.04, 0.04))), TWO_PARTS),
])
def test_duplicate_tets_or_separate_parts_are_refused(make, message):
    positions, tets = make()
    with pytest.raises(TetMeshError, match=f'^organ.vtk: {message}'):
        tetmesh.check(positions, tets, 'organ.vtk')


def test_boxes_sharing_a_face_are_one_solid():
    positions, tets = _merged(_box(), _box((0.04, 0.0, 0.0)))
    assert len(positions) == 2 * 125 - 25  # the shared face's 5 x 5 vertices merged
    tetmesh.check(positions, tets, 'organ.vtk')


def test_a_resolution_too_fine_for_the_organ_is_refused_before_meshing():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    regular = 6.0 * math.sqrt(2.0) * sphere.volume  # tets of edge e fill it: regular / e^3
    edge = (regular / (1.5 * tetmesh.MAX_ORGAN_TETS)) ** (1 / 3)
    with pytest.raises(TetMeshError) as info:
        tetmesh.tetrahedralize(sphere.vertices, sphere.faces, edge, 'liver')
    message = str(info.value)
    assert message.startswith('liver: ')
    assert f'more than the {tetmesh.MAX_ORGAN_TETS:,} tetrahedra' in message
    estimate = float(re.search(r'about ([\d,]+) tetrahedra', message)[1].replace(',', ''))
    assert estimate == pytest.approx(1.5 * tetmesh.MAX_ORGAN_TETS, rel=1e-4)
    suggested = float(re.search(r'set its resolution to ([\d.]+) mm or more', message)[1]) / 1e3
    # the suggestion is enough, and not more than 0.1 mm beyond what is needed
    assert regular / suggested ** 3 <= tetmesh.MAX_ORGAN_TETS
    assert suggested <= (regular / tetmesh.MAX_ORGAN_TETS) ** (1 / 3) + 1e-4
