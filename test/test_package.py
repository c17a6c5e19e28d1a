"""The ament_python package: package.xml declares what the code imports, the requirements files
pin it once each, the version is one, and colcon builds and installs every executable where
`ros2 run` looks (install/haptic_anatomy/lib/haptic_anatomy/<exe>) and the share files."""
import ast
import importlib
import importlib.metadata
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import soft_tissue_sim
from soft_tissue_sim.resources import PACKAGE

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name('colcon')
#: the folders of the installed code, and those of its tests
PACKAGES = ('soft_tissue_sim', 'msgs_util', 'haptic_bridge', 'haptic_anatomy')
CODE = (*PACKAGES, 'launch')
TESTS = ('test',)
#: rosdep key of each third-party module imported: ROS 2 packages by their own name
ROS_PACKAGES = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'std_srvs',
                'geometry_msgs', 'sensor_msgs', 'visualization_msgs', 'diagnostic_msgs', 'launch',
                'launch_ros', 'ament_index_python'}
PYTHON_KEYS = {
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'numba': 'python3-numba',
    'yaml': 'python3-yaml', 'matplotlib': 'python3-matplotlib',
    'mpl_toolkits': 'python3-matplotlib', 'trimesh': 'python3-trimesh-pip',
    'fcl': 'python3-fcl-pip', 'fast_simplification': 'python3-fast-simplification-pip',
    'skimage': 'python3-skimage', 'gmsh': 'python3-gmsh-pip', 'meshio': 'python3-meshio',
    'nibabel': 'python3-nibabel', 'nrrd': 'python3-nrrd-pip', 'mcap': 'python3-mcap-pip',
    'lz4': 'python3-lz4', 'zstandard': 'python3-zstandard',
    'mcap_ros2': 'python3-mcap-ros2-support-pip', 'rosbags': 'python3-rosbags-pip',
    'pytest': 'python3-pytest'}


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


def third_party_imports(folders) -> set[str]:
    """Top-level names of the modules imported by the .py files of ``folders`` that are neither
    the standard library nor this package (nor a module of those folders, e.g. a test helper)."""
    files = [p for folder in folders for p in (REPO / folder).rglob('*.py')]
    own = {*PACKAGES, '__future__'} | {p.stem for p in files}
    names = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name.split('.')[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split('.')[0])
    return {n for n in names if n not in own and n not in sys.stdlib_module_names}


def declared(kind: str) -> set[str]:
    return {e.text for e in ET.parse(REPO / 'package.xml').getroot().findall(kind)}


def rosdep_key(module: str) -> str:
    assert module in ROS_PACKAGES or module in PYTHON_KEYS, \
        f'{module} is imported: add its rosdep key to package.xml and to this test'
    return module if module in ROS_PACKAGES else PYTHON_KEYS[module]


def test_package_xml_declares_every_import_of_the_code_and_of_the_tests():
    # the launch file's launch, launch_ros and ament_index_python, msgs_util's rcl_interfaces,
    # builtin_interfaces, lz4 and zstandard were missing, so `ros2 launch` failed on a base install
    code = third_party_imports(CODE)
    assert {'launch', 'launch_ros', 'ament_index_python', 'lz4', 'zstandard'} <= code
    exec_depends = declared('exec_depend')
    assert {rosdep_key(m) for m in code} <= exec_depends
    test_only = third_party_imports(TESTS) - code
    assert {rosdep_key(m) for m in test_only} <= declared('test_depend')
    # and nothing the installed code does not import is a runtime dependency (rtree: trimesh's)
    assert exec_depends - {rosdep_key(m) for m in code} == {'python3-rtree'}


def pins(name: str) -> dict[str, str]:
    """distribution (normalised) -> pinned version, of one requirements file (not its -r ones)."""
    found = {}
    for line in (REPO / name).read_text().splitlines():
        line = line.split('#')[0].strip()
        if line.startswith('-r '):
            continue
        if line:
            distribution, version = line.split('==')
            found[re.sub(r'[-_.]+', '-', distribution).lower()] = version
    return found


def test_requirements_pin_each_library_once_and_as_installed():
    libraries, machine = pins('requirements-libraries.txt'), pins('requirements.txt')
    assert '-r requirements-libraries.txt' in (REPO / 'requirements.txt').read_text()
    assert not set(libraries) & set(machine)                 # no pin twice
    # the file a ROS 2 install pip-installs: no ROS wheels, build tools or numpy over /opt/ros
    assert not [d for d in libraries if d.startswith(('ros-', 'colcon', 'setuptools', 'wheel'))
                or d == 'numpy']
    # every library the code and the tests import is pinned there (numpy for this machine only)
    distributions = importlib.metadata.packages_distributions()
    for module in (third_party_imports(CODE) | third_party_imports(TESTS)) - ROS_PACKAGES:
        names = {re.sub(r'[-_.]+', '-', d).lower() for d in distributions[module]}
        assert names & set(libraries) or names == {'numpy'} and 'numpy' in machine, module
    # .venv holds what the files pin (lz4 and zstandard came in unpinned, as mcap's dependencies)
    for distribution, version in (libraries | machine).items():
        assert importlib.metadata.version(distribution) == version, distribution


def test_the_name_and_version_are_those_of_package_xml():
    manifest = ET.parse(REPO / 'package.xml').getroot()
    version, name = manifest.findtext('version'), manifest.findtext('name')
    for option, value in (('--version', version), ('--name', name)):
        result = subprocess.run([sys.executable, 'setup.py', option], cwd=REPO,
                                capture_output=True, text=True, timeout=60)
        assert result.stdout.split()[-1] == value, result.stderr
    assert soft_tissue_sim.__version__ == version and PACKAGE == name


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
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info', 'sessions'))
    result = subprocess.run([str(COLCON), 'build', '--base-paths', 'src'], cwd=tmp_path,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    install = tmp_path / 'install' / 'haptic_anatomy'
    for name in console_scripts():
        executable = install / 'lib' / 'haptic_anatomy' / name
        assert executable.is_file(), f'{name} not installed where ros2 run looks'
    share = install / 'share' / 'haptic_anatomy'
    assert (share / 'package.xml').is_file()
    assert (share / 'LICENSE').read_text() == (REPO / 'LICENSE').read_text()
    assert (share / 'bags' / 'sample_session.mcap').stat().st_size == \
        (REPO / 'bags' / 'sample_session.mcap').stat().st_size
    assert (share / 'bags' / 'README.md').is_file()
    assert (share / 'config' / 'scenes' / 'default.yaml').is_file()
    assert (install / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'haptic_anatomy').is_file()
