"""The ament_python package builds with colcon and installs every executable where `ros2 run`
looks (install/haptic_anatomy/lib/haptic_anatomy/<exe>)."""
import importlib
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name('colcon')


def console_scripts() -> dict[str, str]:
    """name -> 'module:function' of setup.py's console_scripts."""
    text = (REPO / 'setup.py').read_text()
    block = text[text.index("'console_scripts': ["):]
    block = block[:block.index(']')]
    entries = [line.strip().strip("',") for line in block.splitlines()[1:] if '=' in line]
    return dict(tuple(part.strip() for part in e.split('=')) for e in entries)


def test_package_xml_is_format_3_and_declares_the_message_packages():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'haptic_anatomy'
    assert root.find('export/build_type').text == 'ament_python'
    depends = {e.text for e in root.findall('exec_depend')}
    assert {'rclpy', 'geometry_msgs', 'sensor_msgs', 'visualization_msgs', 'std_msgs',
            'std_srvs', 'diagnostic_msgs'} <= depends


def test_every_console_script_points_at_a_function():
    scripts = console_scripts()
    assert {'haptic-anatomy', 'haptic_bridge', 'virtual_device', 'simulator',
            'session_recorder'} <= set(scripts)
    for name, target in scripts.items():
        module, function = target.split(':')
        assert callable(getattr(importlib.import_module(module), function)), name


@pytest.mark.skipif(not COLCON.exists(), reason='colcon is not installed in this environment')
def test_colcon_build_installs_every_executable_for_ros2_run(tmp_path):
    source = tmp_path / 'src' / 'haptic_anatomy'
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info', 'bags'))
    result = subprocess.run([str(COLCON), 'build', '--base-paths', 'src'], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    install = tmp_path / 'install' / 'haptic_anatomy'
    for name in console_scripts():
        executable = install / 'lib' / 'haptic_anatomy' / name
        assert executable.is_file(), f'{name} not installed where ros2 run looks'
    share = install / 'share' / 'haptic_anatomy'
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'scenes' / 'default.yaml').is_file()
    assert (install / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'haptic_anatomy').is_file()
