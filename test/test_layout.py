"""The layering of the code: the core loads no ROS, the top-level packages import only those below
them, the offline tools load no ROS node machinery."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The top-level packages, lowest first: each may import only itself and those before it.
LAYERS = ('soft_tissue_sim', 'msgs_util', 'haptic_bridge', 'haptic_anatomy')


def imported_packages(path: Path) -> set[str]:
    """Top-level names of this project's packages that a file imports (anywhere in it)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split('.')[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split('.')[0])
    return names & set(LAYERS)


@pytest.mark.parametrize('package', LAYERS)
def test_each_package_imports_only_the_packages_below_it(package):
    allowed = set(LAYERS[:LAYERS.index(package) + 1])
    wrong = {str(path.relative_to(REPO)): sorted(imported_packages(path) - allowed)
             for path in sorted((REPO / package).rglob('*.py'))
             if imported_packages(path) - allowed}
    assert not wrong, f'{package} imports packages above it: {wrong}'


def loaded_after_import(modules: list[str]) -> set[str]:
    """The modules loaded in a fresh interpreter by importing ``modules``."""
    code = ('import importlib, sys\n'
            f'for name in {modules!r}:\n'
            '    importlib.import_module(name)\n'
            'print("\\n".join(sys.modules))')
    done = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return set(done.stdout.split())


def test_no_module_of_the_core_loads_ros():
    modules = sorted('.'.join(path.relative_to(REPO).with_suffix('').parts).removesuffix(
        '.__init__') for path in (REPO / 'soft_tissue_sim').rglob('*.py'))
    loaded = loaded_after_import(modules)
    assert set(modules) <= loaded
    ros = sorted(m for m in loaded if m.split('.')[0] in ('rclpy', 'rpyutils', *LAYERS[1:]))
    assert not ros, f'the core loads {ros}'


def test_grading_and_resimulation_load_no_node_machinery():
    """Offline tools read files: they decode messages with rclpy's serialization, but neither
    rclpy.node nor a node of the workstation is loaded."""
    loaded = loaded_after_import(['haptic_anatomy.grading.grade', 'haptic_anatomy.resimulate'])
    assert 'rclpy.node' not in loaded
    assert not {m for m in loaded if m.endswith('_node')}, sorted(m for m in loaded
                                                                  if m.endswith('_node'))


#: At most this many lines a source module, and this many lines a module docstring: a module
#: holds one job and says what it holds; reasoning and figures are in docs/.
MAX_MODULE_LINES, MAX_DOCSTRING_LINES = 600, 40


def source_files() -> list[Path]:
    return sorted(p for package in (*LAYERS, 'launch', 'bench') for p in (REPO / package).rglob(
        '*.py'))


def test_modules_are_small_and_say_briefly_what_they_hold():
    too_long = {str(p.relative_to(REPO)): n for p in source_files()
                if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    wordy = {str(p.relative_to(REPO)): n for p in source_files()
             if (n := len((ast.get_docstring(ast.parse(p.read_text()), clean=False) or '')
                          .splitlines())) > MAX_DOCSTRING_LINES}
    assert not too_long, f'modules over {MAX_MODULE_LINES} lines: {too_long}'
    assert not wordy, f'module docstrings over {MAX_DOCSTRING_LINES} lines: {wordy}'


def test_the_code_cites_only_what_the_repository_holds():
    """The model's and the measurements' notes are in docs/, not in files beside the repository."""
    names = ('MODEL' + '.md', 'MEASURED' + '.md')     # spelt so that this file does not cite them
    files = [*source_files(), *(REPO / 'test').rglob('*.py'), *REPO.glob('*.md'),
             *(REPO / 'docs').rglob('*.md'), *(REPO / 'config').rglob('*.yaml')]
    cited = {str(p.relative_to(REPO)) for p in files if any(n in p.read_text() for n in names)}
    assert not cited, f'these cite {" or ".join(names)}, which are not in the repository: {cited}'
