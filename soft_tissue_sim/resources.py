"""The files the package installs beside its code: config/ (parameters, scenes, the rubric),
launch/ and bags/, found in the source tree or in an install prefix's share folder."""
from __future__ import annotations

import os
import sys
from pathlib import Path

#: The name of the ROS package (its share folder, its colcon install folder; package.xml's name).
PACKAGE = 'haptic_anatomy'


def share_directories() -> list[Path]:
    """Each install prefix's ``share`` folder: those of ``$AMENT_PREFIX_PATH`` (a sourced ROS
    install), then ``<sys.prefix>/share`` (this venv: the ROS wheels, a ``pip install``)."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    dirs = []
    for prefix in [*prefixes, sys.prefix]:
        share = Path(prefix) / 'share'
        if share.is_dir() and share not in dirs:
            dirs.append(share)
    return dirs


def share_path(*parts: str) -> Path:
    """A file of the package's share folder (``config/...``, ``launch/...``).

    Looked up beside the Python packages first, when they run from the source tree (the code and
    its configuration then come from the same tree), then in ``<share>/haptic_anatomy`` of each
    of :func:`share_directories` (a colcon install on ``AMENT_PREFIX_PATH``, then this venv,
    where ``pip install`` puts the data files). Returns the first that exists, else the
    source-tree path (whose absence the caller reports).
    """
    source = Path(__file__).resolve().parents[1].joinpath(*parts)
    installed = [share.joinpath(PACKAGE, *parts) for share in share_directories()]
    return next((c for c in [source, *installed] if c.exists()), source)


def default_scene() -> Path:
    """The built-in default scene, ``config/scenes/default.yaml``."""
    return share_path('config', 'scenes', 'default.yaml')
