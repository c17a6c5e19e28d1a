"""Model-build benchmark: the default scene from nothing and from the cache.

Prints one JSON object: cold_s (a fresh process, empty cache: phantom, segmentation, surfaces,
tets, springs), cached_s (a fresh process loading the cached model), particles, springs,
model_bytes (the cached .npz). Run: .venv/bin/python bench/build.py [SCENE.yaml]
"""
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed_build(scene: Path, cache: str) -> tuple[float, dict]:
    env = dict(os.environ, HAPTIC_ANATOMY_CACHE=cache)
    start = time.perf_counter()
    out = subprocess.run([sys.executable, '-m', 'haptic_anatomy.cli', 'build-model', str(scene),
                          '--json'], cwd=REPO, env=env, check=True, capture_output=True, text=True)
    return time.perf_counter() - start, json.loads(out.stdout)


def main() -> None:
    scene = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / 'config' / 'scenes' / 'default.yaml'
    with tempfile.TemporaryDirectory() as cache:
        cold_s, info = timed_build(scene, cache)
        cached_s, again = timed_build(scene, cache)
        assert again['from_cache'] and again['hash'] == info['hash']
        model_bytes = sum(p.stat().st_size for p in Path(cache).glob('*.npz'))
    print(json.dumps({
        'scene': str(scene.relative_to(REPO) if scene.is_relative_to(REPO) else scene),
        'cold_s': round(cold_s, 2), 'cached_s': round(cached_s, 2),
        'particles': info['particles'],
        'springs': sum(o['springs'] for o in info['organs']),
        'model_bytes': model_bytes, 'hash': info['hash'],
    }))


if __name__ == '__main__':
    main()
