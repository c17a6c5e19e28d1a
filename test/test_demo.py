"""``haptic-anatomy demo`` end to end: the node processes over real DDS, the summary and the session
recording, which re-simulates exactly; a child that dies and a Ctrl-C both end the run with every
child stopped (and the recording closed)."""
from __future__ import annotations

import ast
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.context import Context
from test_simulator_node import TOOL_RADIUS, write_scene

from haptic_anatomy.resimulate import resimulate
from haptic_anatomy.workstation_nodes import NODES
from msgs_util.nodes import STREAM_QOS
from msgs_util.session import reading
from soft_tissue_sim.building.builder import model_for_scene

REPO = Path(__file__).resolve().parents[1]

#: The virtual device presses the left block of the two-block scene from above (the demo places
#: the target from the model); it rests 1 cm (scene) above and presses 6 mm in.
PARAMS = f'''
demo:
  ros__parameters:
    probe_organ: left
virtual_device:
  ros__parameters:
    press_direction: [0.0, 0.0, -1.0]
    approach: 0.005
    depth: 0.003
    press_time: 0.4
    hold_time: 0.4
    release_time: 0.4
    rest_time: 0.2
simulator:
  ros__parameters:
    tool_radius: {TOOL_RADIUS}
    diagnostics_rate: 5.0
'''


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp('demo_scene')
    path = write_scene(folder)
    model_for_scene(path)                       # built once, into the session's cache
    (folder / 'params.yaml').write_text(PARAMS)
    return path


def demo_domain() -> int:
    """The demos' ROS domain: not the test session's, whose nodes (of any test of this process)
    the demo would find there and refuse."""
    return 100 + int(os.environ['ROS_DOMAIN_ID']) % 100


def demo(scene: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, '-m', 'haptic_anatomy.demo.demo', '--scene', str(scene), '--params-file',
         str(scene.parent / 'params.yaml'), '--domain-id', str(demo_domain()), *args],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def children_of(stderr: str) -> dict[str, int]:
    return {name: int(pid) for name, pid in re.findall(r'(\w+) \(pid (\d+)\)', stderr)}


def assert_gone(pids) -> None:
    deadline = time.monotonic() + 5.0
    for pid in pids:
        while Path(f'/proc/{pid}').exists() and 'Z' not in _state(pid):
            assert time.monotonic() < deadline, f'child {pid} still running'
            time.sleep(0.05)


def _state(pid: int) -> str:
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return 'Z'
    return stat[stat.rindex(')') + 2]


def test_demo_runs_the_workstation_and_prints_the_summary(scene, tmp_path):
    process = demo(scene, '--duration', '3', '--json', '--record', str(tmp_path))
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, err
    summary = json.loads(out)
    assert summary['exit_codes'] == {'session_recorder': 0, 'simulator': 0, 'haptic_bridge': 0,
                                     'virtual_device': 0}
    assert summary['duration_s'] == pytest.approx(3.0, abs=0.5)
    assert summary['physics_hz'] > 0.0 and summary['physics_target_hz'] == 1000.0
    assert 0.0 < summary['real_time_factor'] <= 1.05
    assert summary['device_poses'] > 1000                     # 1 kHz device, loaded machine
    assert summary['answered_fraction'] > 0.5
    assert 0.0 < summary['p50_ms'] <= summary['p99_ms'] < 100.0, summary
    assert 0.0 < summary['feedback_p50_ms'] <= summary['feedback_p99_ms'] < 100.0, summary
    # it pressed the left block, never the right one
    assert summary['contact_time_s']['left'] > 0.3
    assert summary['contact_time_s']['right'] == 0.0
    assert 0.0 < summary['force_mean_N'] <= summary['force_peak_N'] < 3.0   # 6 mm in 10 kPa
    assert 0.0 < summary['device_force_peak_N'] <= 3.3 + 1e-9          # the bridge's clamp
    assert set(summary['cpu_percent']) == {'session_recorder', 'simulator', 'haptic_bridge',
                                           'virtual_device', 'demo'}
    assert summary['model_hash'] == model_for_scene(scene).hash
    # the target: the tool centre touching the left block's top face from above
    assert summary['probe']['organ'] == 'left'
    x, y, z = summary['probe']['target_scene']
    assert -0.05 < x < -0.01 and -0.02 < y < 0.02 and z == pytest.approx(0.02 + TOOL_RADIUS)
    assert_gone(children_of(err).values())
    # the session: recorded from before the first step, so it re-simulates bit for bit
    session = Path(summary['session_file'])
    report = Path(summary['grade']['report'])
    assert set(tmp_path.iterdir()) == {session, report, Path(summary['grade']['data'])}
    assert report.read_text().startswith('<!DOCTYPE html>')
    result = resimulate(session)
    assert result.steps > 300 and result.missing_steps == 0
    assert result.exact and result.max_force_diff == 0.0, result


def test_a_child_that_dies_ends_the_demo_with_its_log(scene, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('haptic_bridge:\n  ros__parameters:\n    peak_force: 500.0\n')
    process = demo(scene, '--duration', '30', '--params-file', str(bad), '--no-record')
    out, err = process.communicate(timeout=120)
    assert process.returncode == 1, err
    assert 'haptic_bridge ended early (exit status 2)' in err
    assert 'peak_force' in err                      # the tail of the bridge's own log
    assert not out
    children = children_of(err)
    assert set(children) == {'simulator', 'haptic_bridge', 'virtual_device'}
    assert_gone(children.values())
    logs = Path(re.search(r'logs in (\S+)', err).group(1))     # kept for the user to read
    assert (logs / 'haptic_bridge.log').is_file()
    shutil.rmtree(logs)


def test_ctrl_c_stops_every_child_and_closes_the_recording(scene, tmp_path):
    process = demo(scene, '--duration', '30', '--record', str(tmp_path))
    err = ''
    deadline = time.monotonic() + 60.0
    while 'probing for' not in err:
        assert process.poll() is None and time.monotonic() < deadline, err
        err += process.stderr.readline()
    # a second into the session: the loop closes on the first answer of the simulator's
    # executor, and its physics thread (at nice 10) may not have stepped yet on a busy machine
    time.sleep(1.0)
    process.send_signal(signal.SIGINT)
    out, rest = process.communicate(timeout=30)
    assert process.returncode == 130, err + rest
    assert 'interrupted' in rest
    assert_gone(children_of(err).values())
    summary = reading.read_summary(next(tmp_path.glob('session_*.mcap')))   # closed: complete
    assert summary.message_counts()['/physics_step'] > 0


def test_a_domain_in_use_is_refused_before_any_node_starts(scene):
    """Another station's device on the demo's domain (a node publishing measured_cp): the demo
    starts no node, says in one line what it found and which --domain-id to use instead, exit 2.
    Its bridge would have taken these poses and its virtual device driven that station."""
    context = Context()
    rclpy.init(context=context, domain_id=demo_domain())
    station = rclpy.create_node('other_station', context=context)
    device = station.create_publisher(PoseStamped, 'measured_cp', STREAM_QOS)
    forces = station.create_subscription(WrenchStamped, 'servo_cf', lambda _: None, STREAM_QOS)
    matched = 0                                 # the demo's endpoints on the station's topics
    try:
        process = demo(scene, '--duration', '3', '--no-record')
        while process.poll() is None:
            matched = max(matched, device.get_subscription_count(),
                          forces.get_publisher_count())
            time.sleep(0.02)
        out, err = process.communicate(timeout=60)
    finally:
        station.destroy_node()
        rclpy.shutdown(context=context)
    assert process.returncode == 2, err
    assert not out and matched == 0 and not children_of(err)
    errors = [line for line in err.splitlines() if not line.startswith('[demo] ')]
    assert len(errors) == 1, err
    domain = str(demo_domain())
    assert errors[0].startswith(f'haptic-anatomy demo: error: ROS domain {domain} is in use')
    assert 'nodes /other_station;' in errors[0] and '/measured_cp' in errors[0]
    assert re.search(r'--domain-id (\d+)\)$', errors[0]).group(1) != domain



def test_the_demo_and_the_launch_file_start_the_nodes_of_one_table():
    """Each node of the table is a console script of setup.py running its module, with its
    parameter file in config/; the launch file (which cannot run here: no launch wheel) takes
    its nodes from the table, as the demo does."""
    setup = (REPO / 'setup.py').read_text()
    for name, module, params in NODES:
        assert f"'{name} = {module}:main'" in setup
        assert (REPO / 'config' / params).is_file()
    launch = ast.parse((REPO / 'launch' / 'workstation.launch.py').read_text())
    imports = [(node.module, [alias.name for alias in node.names]) for node in ast.walk(launch)
               if isinstance(node, ast.ImportFrom)]
    assert ('haptic_anatomy.workstation_nodes', ['NODES']) in imports
