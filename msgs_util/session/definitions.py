"""ROS message definitions: the schema text rosbag2 stores, its check, the installed types.

:func:`message_definition` follows rosbag2's ``message_definition_cache.cpp``: the type's ``.msg``
text, then each dependency once, after a line of 80 ``=`` and ``MSG: pkg/Type``. Definitions are
read from the installed interface packages (:func:`soft_tissue_sim.resources.share_directories`).
"""
from __future__ import annotations

import functools
import importlib
import json
import re
from pathlib import Path

from soft_tissue_sim.errors import InputError
from soft_tissue_sim.resources import share_directories


class DefinitionError(InputError):
    """A message type whose .msg definition cannot be found or understood."""


_PACKAGE_TYPENAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8',
                              'int16', 'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})
_MAX_DEPTH = 50
DEFINITION_SEPARATOR = '=' * 80


def _split_type_name(type_name: str) -> tuple[str, str, str]:
    match = _PACKAGE_TYPENAME.match(type_name)
    if match is None:
        raise DefinitionError(f'message type {type_name!r} is not of the form pkg/msg/Type')
    package, namespace, name = match.groups()
    return package, (namespace or 'msg/').rstrip('/'), name


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    package, namespace, name = _split_type_name(type_name)
    for share in share_directories():
        path = share / package / namespace / f'{name}.msg'
        if path.is_file():
            return path.read_bytes().decode('utf-8')
    raise DefinitionError(f'no definition of {type_name}: {package}/{namespace}/{name}.msg is in '
                          f'none of {[str(d) for d in share_directories()]}')


def _dependencies(text: str, package: str) -> list[str]:
    found = set()
    for match in _MSG_FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVE_TYPES:
            continue
        found.add(name if '/' in name else f'{package}/{name}')
    return sorted(found)  # rosbag2 keeps them in a std::set: byte-wise order


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The schema text rosbag2 stores for ``type_name`` ('geometry_msgs/msg/PoseStamped').

    The type's ``.msg`` text, then each dependency not yet written (depth first, dependencies of a
    type in byte-wise order) as a line of 80 ``=``, ``MSG: pkg/Type`` and its text. Read from the
    installed interface packages (:func:`share_directories`); raises DefinitionError if a type's
    ``.msg`` file is missing.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise DefinitionError(f'definition of {type_name} nests deeper than {_MAX_DEPTH}')
        text = _msg_text(name)
        out = [text]
        for dependency in _dependencies(text, _split_type_name(name)[0]):
            if dependency not in seen:
                seen.add(dependency)
                out.append(f'\n{DEFINITION_SEPARATOR}\nMSG: {dependency}\n')
                out.append(append(dependency, depth - 1))
        return ''.join(out)

    return append(type_name, _MAX_DEPTH)


#: A line of a .msg text that is not a comment: a field (type, array bound, name, default) or a
#: constant (type, NAME=value).
_MSG_LINE = re.compile(r'[a-zA-Z][a-zA-Z0-9_]*(?:/[a-zA-Z][a-zA-Z0-9_]*){0,2}(?:<=[0-9]+)?'
                       r'(?:\[(?:<=)?[0-9]*\])?\s+[a-zA-Z][a-zA-Z0-9_]*(?:\s*=.*|\s+.*)?')


def check_definition(type_name: str, text: str) -> None:
    """Raise DefinitionError if ``text`` is not a schema of ``type_name`` as
    :func:`message_definition` lays them out: a line that is neither a field, a constant nor a
    comment, a section that does not start with ``MSG: pkg/Type``, or a type used without a
    section (what one damaged byte of a recorded schema leaves)."""
    sections = text.split(f'\n{DEFINITION_SEPARATOR}\n')
    bodies = {type_name: sections[0]}
    for section in sections[1:]:
        head, _, body = section.partition('\n')
        if not head.startswith('MSG: '):
            raise DefinitionError(f'definition of {type_name}: a section starts with '
                                  f"{head[:40]!r}, not 'MSG: pkg/Type'")
        bodies[head.removeprefix('MSG: ')] = body
    for name, body in bodies.items():
        for number, line in enumerate(body.splitlines(), 1):
            line = line.strip()
            if line and not line.startswith('#') and not _MSG_LINE.fullmatch(line):
                raise DefinitionError(f'definition of {type_name}: line {number} of {name} is '
                                      f'neither a field nor a constant: {line[:60]!r}')
        missing = [d for d in _dependencies(body, _split_type_name(name)[0]) if d not in bodies]
        if missing:
            raise DefinitionError(f'definition of {type_name}: {name} uses {", ".join(missing)}, '
                                  'which it does not define')


@functools.lru_cache(maxsize=None)
def _installed_type_hashes() -> dict[str, str]:
    """RIHS01 hash -> 'pkg/msg/Type' of each installed message type (from its ``.json`` type
    description, whose first hash is its own)."""
    found: dict[str, str] = {}
    for share in share_directories():
        for path in sorted(share.glob('*/msg/*.json')):
            try:
                entry = json.loads(path.read_text())['type_hashes'][0]
                found.setdefault(entry['hash_string'], entry['type_name'])
            except (OSError, ValueError, KeyError, IndexError, TypeError):
                continue  # not a type description
    return found


def installed_type(type_hash: str) -> str | None:
    """The installed message type ('pkg/msg/Type') of a ``topic_type_hash`` (RIHS01_...);
    None if there is none."""
    return _installed_type_hashes().get(type_hash)


def interface_file(type_name: str) -> Path | None:
    """The ``<share>/<pkg>/msg/<Type>.msg`` (or ``.idl``) of an installed interface package that
    defines the message type ``type_name``; None if there is none (a service, or a name not of
    that form)."""
    try:
        package, namespace, name = _split_type_name(type_name)
    except DefinitionError:
        return None
    return next((path for share in share_directories() for suffix in ('.msg', '.idl')
                 if namespace == 'msg'
                 and (path := share / package / 'msg' / f'{name}{suffix}').is_file()), None)


def message_class(type_name: str) -> type:
    """The generated Python class of 'pkg/msg/Type'; raises DefinitionError if not installed.

    Only a type that an installed interface package defines (:func:`interface_file`) is
    imported: a recording names its types, and ``importlib`` would run any module it names."""
    package, namespace, name = _split_type_name(type_name)
    if interface_file(type_name) is None:
        raise DefinitionError(f'message type {type_name} is not installed (no {package}/msg/'
                              f'{name}.msg or .idl in any of '
                              f'{[str(d) for d in share_directories()]})')
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError):
        raise DefinitionError(f'message type {type_name} is not installed '
                              f'(no Python module {package}.{namespace}.{name})') from None
