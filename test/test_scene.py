"""Scene YAML validation: a missing, mistyped or unknown field is refused and named."""
from pathlib import Path

import pytest
import yaml

from soft_tissue_sim.building.scene import SceneError, load
from soft_tissue_sim.errors import number_text_hint, yaml_problem

GOOD = {
    'name': 'test',
    'frame_id': 'scene',
    'gravity': [0.0, 0.0, -9.8],
    'volumes': {'ct': {'phantom': 'abdominal_ct'}},
    'organs': [{
        'name': 'liver',
        'source': {'volume': 'ct', 'segment': {'window_hu': [70, 140], 'seed': [0, 0, 0]}},
        'material': {'E': 5000, 'rho': 1060, 'zeta': 0.1},
        'resolution': 0.008,
        'anchors': [{'plane': {'point': [0, 0, 0.1], 'normal': [0, 0, 1]}, 'distance': 0.01}],
    }],
}


def write(tmp_path: Path, data) -> Path:
    path = tmp_path / 'scene.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def edited(change):
    data = yaml.safe_load(yaml.safe_dump(GOOD))
    change(data)
    return data


def test_good_scene_parses(tmp_path):
    scene = load(write(tmp_path, GOOD))
    assert scene.organs[0].material.youngs_modulus == 5000
    assert scene.organs[0].material.bending_ratio == 0.0
    assert scene.organs[0].anchors[0].kind == 'plane'


@pytest.mark.parametrize('change, field', [
    (lambda d: d['organs'][0]['material'].pop('E'), r'organs\[0\]\.material\.E: missing'),
    (lambda d: d['organs'][0]['material'].update(E='soft'), r'organs\[0\]\.material\.E: must be'),
    (lambda d: d['organs'][0]['material'].update(E=-5), r'organs\[0\]\.material\.E: must be'),
    (lambda d: d['organs'][0].update(resolutoin=0.01), r'organs\[0\]\.resolutoin: unknown'),
    (lambda d: d['organs'][0].update(resolution=float('nan')), r'organs\[0\]\.resolution'),
    (lambda d: d.update(gravity=[0, -9.8]), r'gravity: must be a list of 3'),
    (lambda d: d['organs'][0]['source'].update(volume='mri'), r'no volume named .mri.'),
    (lambda d: d['organs'][0]['source']['segment'].update(window_hu=[140, 70]),
     r'window_hu: low must be below high'),
    (lambda d: d['organs'][0]['anchors'][0]['plane'].update(normal=[0, 0, 0]),
     r'normal: must not be the zero vector'),
    (lambda d: d['organs'][0]['anchors'].append({'hard_tissue': 'spine', 'distance': 0.01}),
     r'no hard tissue named .spine.'),
    (lambda d: d.update(interfaces=[{'organs': ['liver', 'kidney'], 'capture_distance': 0.003,
                                     'stiffness': 100}]), r'interfaces\[0\]\.organs'),
    (lambda d: d['organs'].append(d['organs'][0]), r'names must be unique'),
    (lambda d: d.update(organs=[]), r'at least one organ'),
    (lambda d: d['organs'][0]['material'].update(E='5e3'), r"got '5e3' \(YAML reads 5e3 as text"),
    (lambda d: d.update({None: 3}), r'the scene: the name None is not a text'),   # a traceback
    (lambda d: d.update(volumes={1: {}, 'ct': {}}), r'volumes: the name 1 is not a text'),
])
def test_bad_field_is_named(tmp_path, change, field):
    with pytest.raises(SceneError, match=field):
        load(write(tmp_path, edited(change)))


def test_missing_mesh_file_and_bad_yaml(tmp_path):
    data = edited(lambda d: d['organs'][0].update(source={'mesh': 'nowhere.stl', 'units': 'mm'}))
    with pytest.raises(SceneError, match=r'organs\[0\]\.source\.mesh: no such file'):
        load(write(tmp_path, data))
    bad = tmp_path / 'bad.yaml'
    bad.write_text('name: x\norgans: [\n')
    with pytest.raises(SceneError, match='not valid YAML at line 3, column 1: ') as error:
        load(bad)
    assert '\n' not in str(error.value)
    with pytest.raises(SceneError, match='cannot read'):
        load(tmp_path / 'absent.yaml')


def test_the_number_hint_and_yaml_messages_say_what_the_parser_saw():
    # only an exponent without a point is a float YAML 1.1 reads as text; a quoted number is not
    assert 'write it with a point' in number_text_hint('5e3') and number_text_hint('1E-4')
    assert number_text_hint('5') == number_text_hint('nan') == number_text_hint(5) == ''
    for text, said in (('a: 1\n---\nb: 2\n', 'at line 2, column 1: expected a single document'),
                       ('a: \x07\n', 'at an unknown place: unacceptable character')):
        with pytest.raises(yaml.YAMLError) as error:
            yaml.safe_load(text)
        assert yaml_problem(error.value).startswith(said)
