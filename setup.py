"""ament_python package of the haptic anatomy workstation."""
import xml.etree.ElementTree as ET
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

#: package.xml holds the name and the version (soft_tissue_sim.resources.PACKAGE and
#: soft_tissue_sim/__init__.py repeat them for the code; test_package checks)
_MANIFEST = ET.parse(Path(__file__).resolve().with_name('package.xml')).getroot()
PACKAGE, VERSION = _MANIFEST.findtext('name'), _MANIFEST.findtext('version')

setup(
    name=PACKAGE,
    version=VERSION,
    packages=find_packages(include=['soft_tissue_sim*', 'msgs_util*', 'haptic_bridge*',
                                    'haptic_anatomy*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml', 'LICENSE']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE + '/config/scenes', glob('config/scenes/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
        # the sample session (2.6 MB) and what it is, for resimulate, grade and replay
        ('share/' + PACKAGE + '/bags', ['bags/sample_session.mcap', 'bags/README.md']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='Haptic anatomy workstation team',
    maintainer_email='haptic-anatomy@example.org',
    description='Soft-tissue simulation with force feedback for anatomy teaching (ROS 2).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'haptic-anatomy = haptic_anatomy.cli:main',
            'simulator = haptic_anatomy.simulator_node:main',
            'haptic_bridge = haptic_bridge.bridge_node:main',
            'virtual_device = haptic_bridge.virtual_device:main',
            'session_recorder = haptic_anatomy.recorder_node:main',
        ],
    },
)
