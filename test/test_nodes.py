"""msgs_util.nodes, over real rclpy: the parameters a node is given but does not declare, and
what each node's --help says about its parameters."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy

from haptic_anatomy.recorder_node import SessionRecorder, main as recorder_main
from haptic_anatomy.simulator_node import Simulator, main as simulator_main
from haptic_bridge.bridge_node import HapticBridge, main as bridge_main
from haptic_bridge.virtual_device import VirtualDevice, main as virtual_device_main
from msgs_util.nodes import undeclared_overrides

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config'


def given(make_node, *ros_args: str) -> dict[str, str]:
    """undeclared_overrides of the node ``make_node()`` builds under these ROS arguments."""
    rclpy.init(args=['node', '--ros-args', *ros_args])
    try:
        node = make_node()
        try:
            return undeclared_overrides(node)
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.parametrize('make_node, files', [
    (HapticBridge, ['bridge.yaml']),
    (VirtualDevice, ['virtual_device.yaml', 'demo.yaml']),
    (Simulator, ['simulator.yaml', 'demo.yaml']),
    (SessionRecorder, ['recorder.yaml']),
], ids=['bridge', 'virtual_device', 'simulator', 'recorder'])
def test_the_shipped_parameter_files_hold_only_declared_parameters(make_node, files, tmp_path):
    # a parameter renamed in the code but not in its file would be ignored without a word
    args = [a for f in files for a in ('--params-file', str(CONFIG / f))]
    if make_node is SessionRecorder:            # it creates its session file at once
        args += ['-p', f'output:={tmp_path / "session.mcap"}']
    assert given(make_node, *args) == {}


def test_a_typo_is_reported_with_the_closest_declared_name():
    assert given(HapticBridge, '-p', 'peak_forse:=2.0', '-p', 'zzz:=1', '-p',
                 'scale:=2.0') == {'peak_forse': 'peak_force', 'zzz': ''}


def test_a_node_started_with_a_typo_warns_and_runs(tmp_path):
    log = tmp_path / 'stderr.txt'
    with log.open('w') as err:
        node = subprocess.Popen([sys.executable, '-m', 'haptic_bridge.virtual_device',
                                 '--ros-args', '-p', 'aproach:=0.01'], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 30.0
        while 'aproach' not in log.read_text() and node.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert node.poll() is None, log.read_text()    # a warning, not a refusal
        node.send_signal(signal.SIGINT)
        assert node.wait(timeout=10) == 0
    finally:
        node.kill()
        node.wait()
    text = log.read_text()
    assert "parameter 'aproach' is not a parameter of this node: ignored (did you mean " \
           "'approach'?)" in text, text
    assert 'WARN' in text


@pytest.mark.parametrize('main, params_file, node', [
    (bridge_main, 'bridge.yaml', 'haptic_bridge'),
    (virtual_device_main, 'virtual_device.yaml', 'virtual_device'),
    (simulator_main, 'simulator.yaml', 'simulator'),
    (recorder_main, 'recorder.yaml', 'session_recorder'),
], ids=['bridge', 'virtual_device', 'simulator', 'recorder'])
def test_help_names_the_nodes_own_parameter_file_and_ros2_param_describe(main, params_file, node,
                                                                         capsys):
    # every node's --help once named config/bridge.yaml, a relative path of the source tree
    file_size_signal = signal.getsignal(signal.SIGXFSZ)     # the recorder's main() sets it
    try:
        with pytest.raises(SystemExit) as done:
            main(['node', '--help'])
    finally:
        signal.signal(signal.SIGXFSZ, file_size_signal)
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert f'{CONFIG / params_file}\n' in text               # the file the node's code uses
    assert f'share/haptic_anatomy/config/{params_file}' in text     # where it is installed
    assert f'ros2 param describe /{node} NAME' in text
    assert 'read-only' in text
    assert [f for f in ('bridge.yaml', 'virtual_device.yaml', 'simulator.yaml', 'recorder.yaml')
            if f in text] == [params_file]
