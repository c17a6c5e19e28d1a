"""Shared fixtures: the real organ meshes of ../shared/data, an isolated ROS graph, a model cache."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / 'shared' / 'data'


@pytest.fixture(scope='session')
def shared_data() -> Path:
    """../shared/data (real organ meshes); tests that use it skip where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f'real organ meshes not available: {SHARED_DATA} is absent')
    return SHARED_DATA


@pytest.fixture(autouse=True, scope='session')
def _isolated_environment(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Every test run gets its own model cache, ROS domain and localhost-only discovery."""
    os.environ['HAPTIC_ANATOMY_CACHE'] = str(tmp_path_factory.mktemp('model-cache'))
    os.environ.setdefault('ROS_DOMAIN_ID', str(10 + os.getpid() % 90))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
