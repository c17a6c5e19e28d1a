"""The model builder on real organ meshes (../shared/data) and on broken input."""
import json
import os
import re
from pathlib import Path

import meshio
import nrrd
import numpy as np
import pytest
import trimesh
import yaml

from haptic_anatomy import cli
from soft_tissue_sim.building import tetmesh
from soft_tissue_sim.building.builder import model_for_scene
from soft_tissue_sim.building.creation import box_tetmesh
from soft_tissue_sim.building.surface import SurfaceError, load_surface
from soft_tissue_sim.building.tetmesh import TetMeshError

MATERIAL = {'E': 5000, 'rho': 1060, 'zeta': 0.1}


def scene_file(tmp_path: Path, organs, interfaces=(), name='scene.yaml') -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump({'name': 'test', 'organs': list(organs),
                                    'interfaces': list(interfaces)}))
    return path


def organ(name, mesh, units='mm', resolution=0.008, **extra):
    return {'name': name, 'source': {'mesh': str(mesh), 'units': units},
            'material': MATERIAL, 'resolution': resolution, **extra}


def build_json(capsys, *args) -> dict:
    assert cli.main(['build-model', *map(str, args), '--json']) == 0
    return json.loads(capsys.readouterr().out)


def test_sofa_liver_msh_loads_as_its_own_nodes_and_tets(shared_data, tmp_path, capsys):
    path = scene_file(tmp_path, [organ('liver', shared_data / 'sofa/liver.msh', units='cm')])
    info = build_json(capsys, path)
    liver = info['organs'][0]
    assert (liver['particles'], liver['tets']) == (181, 596)
    assert liver['surface_triangles'] == 276  # the boundary of SOFA's mesh: 140 vertices, 276 faces
    # its skin: that boundary subdivided once (each edge's midpoint a new vertex)
    assert (liver['skin_vertices'], liver['skin_triangles']) == (140 + 276 * 3 // 2, 4 * 276)
    assert liver['mass_kg'] == pytest.approx(1060 * liver['volume_m3'])


def test_open_lapgym_liver_is_repaired_and_says_so(shared_data):
    mesh, notes = load_surface(shared_data / 'lapgym/liver_visual.stl', 'mm', 0.001)
    assert mesh.is_watertight and mesh.volume > 0
    assert any(n.startswith('dropped') and 'small components' in n for n in notes)
    assert any(n.startswith('filled 1 hole') for n in notes)
    assert 0.15 < mesh.extents.max() < 0.25  # metres


def test_lapgym_liver_and_gallbladder_get_repulsive_springs(shared_data, tmp_path, capsys):
    lap = shared_data / 'lapgym'
    path = scene_file(
        tmp_path, [organ('liver', lap / 'liver_volumetric.vtk'),
                   organ('gallbladder', lap / 'gallbladder_volumetric.vtk')],
        [{'organs': ['gallbladder', 'liver'], 'capture_distance': 0.005, 'stiffness': 300,
          'attached': True}])
    info = build_json(capsys, path)
    assert info['interfaces'][0]['pairs'] > 0
    assert any('lie inside liver' in n for n in info['notes'])  # the meshes overlap
    model = model_for_scene(path)
    pairs = model.interface_pairs
    assert np.all(model.particle_organ[pairs[:, 0]] == 1)  # gallbladder side first
    assert np.all(model.particle_organ[pairs[:, 1]] == 0)
    gaps = np.linalg.norm(model.rest_positions[pairs[:, 1]] - model.rest_positions[pairs[:, 0]],
                          axis=1)
    assert gaps.max() <= 0.005


def test_surface_mesh_is_tetrahedralised_deterministically(shared_data, tmp_path, capsys):
    path = scene_file(tmp_path, [organ('liver', shared_data / 'sofa/liver-smooth.obj',
                                       units='cm', resolution=0.006)])
    first = build_json(capsys, path, '--no-cache')
    second = build_json(capsys, path, '--no-cache')
    assert first['hash'] == second['hash']
    assert first['organs'][0]['particles'] > 300
    third = build_json(capsys, path)
    fourth = build_json(capsys, path)
    assert not third['from_cache'] and fourth['from_cache']
    assert fourth['hash'] == first['hash']
    # the tet mesh fills the surface it was made from
    source = trimesh.load(shared_data / 'sofa/liver-smooth.obj')
    assert first['organs'][0]['volume_m3'] == pytest.approx(source.volume * 1e-6, rel=0.05)


def sphere_file(tmp_path: Path, name: str, mesh: trimesh.Trimesh) -> Path:
    path = tmp_path / name
    mesh.export(path)
    return path


def test_inward_normals_are_flipped(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    sphere.invert()
    mesh, notes = load_surface(sphere_file(tmp_path, 'inward.stl', sphere), 'mm', 0.001)
    assert mesh.volume > 0
    assert 'normals pointed inward: flipped' in notes


@pytest.mark.parametrize('make, units, message', [
    (lambda: trimesh.creation.icosphere(radius=30.0), 'm', 'not plausible for an organ'),
    (lambda: trimesh.Trimesh(*_half_sphere()), 'mm', 'opening of perimeter'),
])
def test_unrepairable_surfaces_are_refused(tmp_path, make, units, message):
    path = sphere_file(tmp_path, 'bad.stl', make())
    with pytest.raises(SurfaceError, match=message):
        load_surface(path, units, {'m': 1.0, 'mm': 0.001}[units])


def test_a_garbage_stl_is_refused_as_holding_no_triangles(tmp_path):
    # trimesh reads a binary STL that does not parse as text, guessing its encoding with
    # charset_normalizer: without it, 'No module named' reached the user
    path = tmp_path / 'garbage.stl'
    path.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(SurfaceError, match='garbage.stl: the file holds no triangles'):
        load_surface(path, 'mm', 0.001)


def test_a_mesh_that_is_not_a_regular_file_is_refused_so(tmp_path, capsys):
    fifo = tmp_path / 'pipe.stl'
    os.mkfifo(fifo)                  # read, it would wait for a writer forever
    with pytest.raises(SurfaceError, match='pipe.stl: not a regular file'):
        load_surface(fifo, 'mm', 0.001)
    for special in (fifo, Path('/dev/zero')):
        err = _build_error(capsys, scene_file(tmp_path, [organ('liver', special)]))
        assert f'not a regular file (a device, pipe or socket): {special}' in err
    os.mkfifo(tmp_path / 'pipe.vtk')
    with pytest.raises(TetMeshError, match='pipe.vtk: not a regular file'):
        tetmesh.read(tmp_path / 'pipe.vtk')


def _half_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    keep = sphere.triangles_center[:, 2] > 0
    return sphere.vertices, sphere.faces[keep]


def test_refusal_exits_2_with_the_file_named_and_writes_nothing(tmp_path, capsys):
    bad = sphere_file(tmp_path, 'huge.stl', trimesh.creation.icosphere(radius=30.0))
    path = scene_file(tmp_path, [organ('liver', bad, units='m')])
    out = tmp_path / 'model.npz'
    assert cli.main(['build-model', str(path), '-o', str(out)]) == 2
    err = capsys.readouterr().err
    assert 'huge.stl' in err and 'not plausible' in err and 'Traceback' not in err
    assert not out.exists() and not list(tmp_path.glob('*.tmp'))


def test_anchor_that_fixes_nothing_is_refused(tmp_path, capsys):
    sphere = sphere_file(tmp_path, 'ball.stl', trimesh.creation.icosphere(radius=30.0))
    anchor = {'box': {'min': [1, 1, 1], 'max': [2, 2, 2]}}
    path = scene_file(tmp_path, [organ('ball', sphere, resolution=0.01, anchors=[anchor])])
    assert cli.main(['build-model', str(path)]) == 2
    assert 'organs[0].anchors[0] (box) fixes no particle' in capsys.readouterr().err


def test_plane_anchor_fixes_the_particles_near_it(tmp_path):
    sphere = sphere_file(tmp_path, 'ball.stl', trimesh.creation.icosphere(radius=30.0))
    anchor = {'plane': {'point': [0, 0, -0.03], 'normal': [0, 0, 1]}, 'distance': 0.01}
    path = scene_file(tmp_path, [organ('ball', sphere, resolution=0.01, anchors=[anchor])])
    model = model_for_scene(path)
    z = model.rest_positions[:, 2]
    np.testing.assert_array_equal(model.fixed, np.abs(z + 0.03) <= 0.01)
    assert 0 < model.fixed.sum() < model.n_particles


def test_default_scene_builds_from_the_phantom_and_comes_back_from_cache(capsys):
    default = Path(__file__).resolve().parents[1] / 'config' / 'scenes' / 'default.yaml'
    info = build_json(capsys, default)
    keys = {'name', 'particles', 'tets', 'springs', 'surface_triangles', 'volume_m3', 'mass_kg',
            'fixed', 'skin_vertices', 'skin_triangles'}
    assert all(keys <= set(o) for o in info['organs'])
    organs = {o['name']: o for o in info['organs']}
    assert set(organs) == {'liver', 'gallbladder', 'kidney'}
    assert info['particles'] >= 4000
    assert 1.2e-3 < organs['liver']['volume_m3'] < 1.9e-3
    assert organs['liver']['fixed'] > 0 and organs['kidney']['fixed'] > 0
    assert info['interfaces'][0]['organs'] == ['gallbladder', 'liver']
    assert info['interfaces'][0]['pairs'] > 50
    assert info['hard_tissue'] == ['skeleton']
    model = model_for_scene(default)
    liver = model.rest_positions[model.organ_slice('particle', model.organ_index('liver'))]
    assert 0.15 <= np.ptp(liver[:, 0]) <= 0.20  # a liver 15-20 cm wide, in metres
    again = build_json(capsys, default)
    assert again['from_cache'] and again['hash'] == info['hash']


def _build_error(capsys, path: Path) -> str:
    """stderr of a build that must be refused (exit 2) without a traceback."""
    assert cli.main(['build-model', str(path), '--no-cache']) == 2
    captured = capsys.readouterr()
    assert 'Traceback' not in captured.err and captured.out == ''
    return captured.err


def test_an_unreadable_tet_mesh_exits_2_naming_the_file(tmp_path, capsys):
    empty = tmp_path / 'empty.vtk'
    empty.write_bytes(b'')
    err = _build_error(capsys, scene_file(tmp_path, [organ('liver', empty)]))
    assert f'{empty}: meshio cannot read it' in err


def test_a_tet_mesh_of_two_overlapping_copies_is_refused(tmp_path, capsys):
    positions, tets = box_tetmesh(np.full(3, 40.0), 10.0)  # mm
    path = tmp_path / 'twice.vtk'
    meshio.write(path, meshio.Mesh(np.vstack([positions, positions + [5.0, 0, 0]]),
                                   [('tetra', np.vstack([tets, tets + len(positions)]))]))
    err = _build_error(capsys, scene_file(tmp_path, [organ('liver', path)]))
    assert f'{path}: the tetrahedra form 2 separate parts' in err


def test_a_resolution_too_fine_for_a_real_gallbladder_is_refused_before_meshing(
        shared_data, tmp_path, capsys):
    path = scene_file(tmp_path, [organ('gb', shared_data / 'lapgym/gallbladder_visual.stl',
                                       resolution=0.0005)])
    err = _build_error(capsys, path)
    assert re.search(r'gb: about [\d,]+ tetrahedra expected at a resolution of 0.5 mm', err)
    assert 'set its resolution to' in err


def test_a_volume_in_metres_that_holds_millimetres_is_refused(tmp_path, capsys):
    data = np.zeros((40, 40, 40), np.uint8)
    data[10:30, 10:30, 10:30] = 3
    volume = tmp_path / 'labels.nrrd'  # 1.5 mm voxels, but the header says metres
    nrrd.write(str(volume), data, {'space': 'right-anterior-superior',
                                   'space directions': np.diag([1.5, 1.5, 1.5]),
                                   'space units': ['m', 'm', 'm']})
    path = tmp_path / 'scene.yaml'
    path.write_text(yaml.safe_dump({
        'volumes': {'ct': {'path': str(volume)}},
        'organs': [{'name': 'liver', 'source': {'volume': 'ct', 'label': 3},
                    'material': MATERIAL, 'resolution': 0.008}]}))
    err = _build_error(capsys, path)
    assert f"liver (volume 'ct': {volume}): 30 m across with voxels of 1500 x 1500 x 1500 mm" \
        in err and 'not plausible for an organ' in err


#: numpy's transcendental functions, whose vector code (and so whose last bits) is chosen per
#: processor at run time: AVX-512 routines on an Intel Xeon, the C library's on an AMD EPYC.
VECTOR_MATHS = ('exp', 'exp2', 'expm1', 'log', 'log2', 'log10', 'log1p', 'cbrt', 'sin', 'cos',
                'tan', 'arcsin', 'arccos', 'arctan', 'arctan2', 'sinh', 'cosh', 'tanh', 'power',
                'hypot')


def test_the_default_model_does_not_depend_on_the_processors_vector_maths(monkeypatch):
    """The model (and its hash) must be the same on every processor: numpy's transcendental
    functions, each moved by one unit in the last place as another processor's would be, leave
    the default scene's model bit for bit as it was (np.cbrt in the spring stiffness changed it)."""
    from soft_tissue_sim.building import builder, scene
    default = Path(__file__).resolve().parents[1] / 'config/scenes/default.yaml'
    expected = model_for_scene(default).hash
    called = set()

    def moved(name, ufunc):
        def function(*args, **kwargs):
            out = ufunc(*args, **kwargs)
            if isinstance(out, np.ndarray) and out.dtype.kind == 'f' and out.size:
                called.add(name)
                return np.nextafter(out, np.inf).astype(out.dtype)
            return out
        return function

    for name in VECTOR_MATHS:
        monkeypatch.setattr(np, name, moved(name, getattr(np, name)))
    assert builder.build(scene.load(default)).hash == expected
    assert called == {'sin'}, called   # the phantom's float32 waves, rounded away to int16 HU
