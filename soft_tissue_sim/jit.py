"""The numba compilation options of the kernels, and where their compiled code is cached.

``cache=True`` keeps compiled kernels on disk, but numba checks only the source file of each
kernel: a kernel that calls (or inlines) a kernel of another module keeps its old code when only
that other module changed, and two processes then compute different bits (seen while the
physics was tuned). So the cache of this package lives in a folder named by a hash of all its
source files, ``$HAPTIC_ANATOMY_NUMBA_CACHE``, else ``~/.cache/haptic_anatomy/numba/<hash>``; any
change of the code starts a fresh one (the first run after it compiles, about 25 s on this
machine). ``$NUMBA_CACHE_DIR``, when set, wins, as numba documents.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

#: The kernels' options: compiled code cached on disk, no GIL held (the simulator's executor
#: runs meanwhile), numpy's error model (no division-by-zero checks, as numpy does). No fastmath
#: flag: even ``contract`` alone (a * b + c fused) makes cached code differ from freshly compiled
#: code in the last bit, and re-simulation needs the same bits in every process.
JIT = dict(cache=True, error_model='numpy', nogil=True)


def source_hash() -> str:
    """Hex digest (16 characters) of every Python source file of this package."""
    digest = hashlib.sha256()
    root = Path(__file__).parent
    for path in sorted(root.rglob('*.py')):
        digest.update(path.relative_to(root).as_posix().encode() + b'\0' + path.read_bytes())
    return digest.hexdigest()[:16]


def _cache_folder() -> str:
    root = os.environ.get('HAPTIC_ANATOMY_NUMBA_CACHE')
    root = Path(root) if root else Path.home() / '.cache' / 'haptic_anatomy' / 'numba'
    return str(root / source_hash())


if not os.environ.get('NUMBA_CACHE_DIR'):
    numba.config.CACHE_DIR = _cache_folder()
