"""TRAJ.csv reading and interpolation, and the `haptic-anatomy simulate` command."""
import math

import numpy as np
import pytest
import trimesh

from haptic_anatomy import cli
from soft_tissue_sim.headless.trajectory import TrajectoryError, read_trajectory


def write(path, text):
    path.write_text(text)
    return path


def test_reads_columns_in_any_order_units_and_quaternions(tmp_path):
    traj = read_trajectory(write(tmp_path / 'a.csv', 'z,t,y,x\n1,0,2,3\n4,0.5,5,6\n'), 'mm')
    assert np.allclose(traj.times, [0.0, 0.5])
    assert np.allclose(traj.positions, [[0.003, 0.002, 0.001], [0.006, 0.005, 0.004]])
    assert np.allclose(traj.orientations, [[0, 0, 0, 1], [0, 0, 0, 1]])
    traj = read_trajectory(write(tmp_path / 'b.csv',
                                 '# probe\nt,x,y,z,qx,qy,qz,qw\n\n0,0,0,0,0,0,0,2\n'))
    assert np.allclose(traj.orientations, [[0, 0, 0, 1]])


def test_poses_are_interpolated_linearly_and_by_slerp(tmp_path):
    s = math.sin(math.pi / 4)
    traj = read_trajectory(write(tmp_path / 'a.csv', 't,x,y,z,qx,qy,qz,qw\n'
                                 f'1,0,0,0,0,0,0,1\n3,0.2,0,-0.1,0,0,{s},{s}\n'))
    middle = traj.pose(2.0)
    assert np.allclose(middle.position, [0.1, 0.0, -0.05])
    angle = math.pi / 4                                  # half of the 90 degree turn about z
    assert np.allclose(middle.orientation, [0, 0, math.sin(angle / 2), math.cos(angle / 2)])
    assert np.allclose(traj.pose(1.5).position, [0.05, 0.0, -0.025])
    assert np.array_equal(traj.pose(0.0).position, traj.positions[0])     # held before the start
    assert np.array_equal(traj.pose(9.0).position, traj.positions[-1])    # and after the end


@pytest.mark.parametrize('text, message', [
    ('t,x,y,z\n0,0,0,0\n0.2,0,0,0\n0.1,0,0,0\n', 'line 4: time 0.1 s is not after'),
    ('t,x,y,z\n0,0,0,0\n0.1,0,0,0\n0.1,0,0,1\n', 'line 4: time 0.1 s is not after'),
    ('t,x,y,z\n0,0,0,0\n0.1,nan,0,0\n', 'line 3: column x'),
    ('t,x,y,z\n0,0,0,0\n0.1,0,inf,0\n', 'line 3: column y'),
    ('t,x,z\n0,0,0\n', 'line 1: missing column y'),
    ('t,x,y,z\n0,0,zero,0\n', "line 2: column y: 'zero' is not a number"),
    ('t,x,y,z\n0,0,0\n', 'line 2: 3 values'),
    ('t,x,y,z,qx,qy,qz\n0,0,0,0,0,0,0\n', 'line 1: missing column qw'),
    ('t,x,y,z,speed\n0,0,0,0,1\n', "line 1: unknown column 'speed'"),
    ('t,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,0\n', 'line 2: the quaternion'),
    ('t,x,y,z\n', 'no data rows'),
    ('', 'empty trajectory'),
])
def test_bad_trajectories_are_refused_naming_the_line(tmp_path, text, message):
    path = write(tmp_path / 'bad.csv', text)
    with pytest.raises(TrajectoryError, match=message) as refused:
        read_trajectory(path)
    assert str(path) in str(refused.value)


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    """A one-organ scene: a 60 x 60 x 30 mm slab (a surface mesh) anchored at its bottom."""
    folder = tmp_path_factory.mktemp('scene')
    box = trimesh.creation.box(extents=[0.06, 0.06, 0.03])
    box.export(folder / 'slab.stl')
    (folder / 'slab.yaml').write_text(
        'name: slab\n'
        'gravity: [0.0, 0.0, -9.8]\n'
        'organs:\n'
        '  - name: slab\n'
        '    source: {mesh: slab.stl}\n'
        '    material: {E: 5000.0, rho: 1000.0, zeta: 0.2, beta: 0.05}\n'
        '    resolution: 0.006\n'
        '    anchors:\n'
        '      - {plane: {point: [0, 0, -0.015], normal: [0, 0, 1]}, distance: 0.001}\n')
    return folder / 'slab.yaml'


PRESS = 't,x,y,z\n0.0,0,0,0.03\n0.2,0,0,0.016\n0.3,0,0,0.016\n0.45,0,0,0.03\n'   # metres


def simulate(scene, trajectory, out, *options):
    return cli.main(['simulate', str(scene), '--trajectory', str(trajectory), '--out', str(out),
                     '--tool', '{shape: sphere, radius: 0.005}', *options])


def read_result(path):
    header = path.read_text().splitlines()[0]
    return header, np.loadtxt(path, delimiter=',', skiprows=1)


def test_simulate_writes_one_row_per_step(scene, tmp_path, capsys):
    trajectory = write(tmp_path / 'press.csv', PRESS)
    assert simulate(scene, trajectory, tmp_path / 'result.csv') == 0
    assert 'real-time factor' in capsys.readouterr().out
    header, rows = read_result(tmp_path / 'result.csv')
    assert header == 't,x,y,z,fx,fy,fz,contacts'
    assert rows.shape == (451, 8)                              # 0.45 s at 1 ms, both ends
    assert np.allclose(rows[:, 0], np.arange(451) * 1e-3)
    assert np.allclose(rows[200, 1:4], [0.0, 0.0, 0.016])      # the tool follows the trajectory
    pressing = rows[:, 7] > 0
    assert pressing[170:300].all() and not pressing[:20].any() and not pressing[-20:].any()
    assert rows[250, 6] > 0.01                                  # pressing down pushes the hand up
    assert np.all(rows[~pressing, 4:7] == 0.0)                  # no contact, no force


def test_a_trajectory_far_from_the_organs_is_warned_about(scene, tmp_path, capsys):
    # millimetres read as metres: the tool runs 16-30 m above a 60 mm slab, and feels nothing
    trajectory = write(tmp_path / 'mm.csv', 't,x,y,z\n0.0,0,0,30\n0.05,0,0,16\n')
    assert simulate(scene, trajectory, tmp_path / 'result.csv') == 0
    err = capsys.readouterr().err
    assert 'never comes nearer than 16 m to the organs' in err
    assert '--trajectory-units mm' in err
    assert simulate(scene, trajectory, tmp_path / 'result.csv', '--trajectory-units', 'mm') == 0
    assert 'warning' not in capsys.readouterr().err


def test_millimetre_trajectory_and_explicit_integrator(scene, tmp_path):
    metres, millimetres = tmp_path / 'm.csv', tmp_path / 'mm.csv'
    write(metres, PRESS)
    write(millimetres, 't,x,y,z\n0.0,0,0,30\n0.2,0,0,16\n0.3,0,0,16\n0.45,0,0,30\n')
    assert simulate(scene, metres, tmp_path / 'a.csv') == 0
    assert simulate(scene, millimetres, tmp_path / 'b.csv', '--trajectory-units', 'mm') == 0
    assert np.allclose(read_result(tmp_path / 'a.csv')[1], read_result(tmp_path / 'b.csv')[1])
    # the explicit scheme within its step limit (at 1 ms it diverges on this slab)
    assert simulate(scene, metres, tmp_path / 'c.csv', '--integrator', 'explicit', '--dt',
                    '0.0002') == 0
    explicit, implicit = read_result(tmp_path / 'c.csv')[1], read_result(tmp_path / 'a.csv')[1]
    assert explicit.shape == (2251, 8)
    assert explicit[1250, 6] == pytest.approx(implicit[250, 6], rel=0.3)   # pressed, t = 0.25 s


def test_simulate_refuses_a_bad_trajectory_with_exit_status_2(scene, tmp_path, capsys):
    trajectory = write(tmp_path / 'bad.csv', 't,x,y,z\n0,0,0,0.03\n0.1,0,0,0.02\n0.05,0,0,0\n')
    assert simulate(scene, trajectory, tmp_path / 'result.csv') == 2
    error = capsys.readouterr().err
    assert 'line 4' in error and 'Traceback' not in error
    assert not (tmp_path / 'result.csv').exists()


def test_simulate_refuses_a_dt_outside_the_simulator_nodes_range(scene, tmp_path, capsys):
    press = write(tmp_path / 'press.csv', PRESS)
    for dt in ('10', '1e-7'):
        assert simulate(scene, press, tmp_path / 'result.csv', '--dt', dt) == 2
        assert '--dt must be from 1e-05 to 0.05 s' in capsys.readouterr().err
    assert not (tmp_path / 'result.csv').exists()


def test_simulate_refuses_a_run_too_long_and_stops_one_that_diverges(scene, tmp_path, capsys):
    # nanosecond times read as seconds: ten million seconds
    long = write(tmp_path / 'long.csv', 't,x,y,z\n0,0,0,0.03\n10000000,0,0,0.03\n')
    assert simulate(scene, long, tmp_path / 'long_result.csv') == 2
    assert 'more than 3600000 (are its times in seconds?)' in capsys.readouterr().err
    # the explicit scheme beyond its step limit: it diverged; now it is refused at start
    press = write(tmp_path / 'press.csv', PRESS)
    assert simulate(scene, press, tmp_path / 'diverged.csv', '--integrator', 'explicit',
                    '--dt', '0.004') == 2
    error = capsys.readouterr().err
    assert 'beyond the step limit of the explicit integrator' in error
    assert 'stable up to dt = ' in error and 'Traceback' not in error
    assert not (tmp_path / 'diverged.csv').exists()
