"""The one error type for bad input (files, scenes, trajectories, parameters).

Every refusal of bad input raises a subclass of :class:`InputError` whose message names the file
and the problem; the command-line tool prints it and exits with status 2, never a traceback.
"""
import os
import re
import stat

import yaml

#: A float that YAML 1.1 (PyYAML) reads as text: an exponent without a point (5e3, 1E-4).
_POINTLESS_FLOAT = re.compile(r'[-+]?[0-9]+[eE][-+]?[0-9]+')


class InputError(ValueError):
    """Input that the workstation refuses, with a message fit for the user."""


def file_problem(path: str | os.PathLike) -> str:
    """Why ``path`` cannot be read as an input file: 'no such file', 'not a regular file (a
    directory)' or '(a device, pipe or socket)', or '' for a regular file (or a link to one).
    A pipe is never opened: reading one would wait for a writer."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return 'no such file'
    except OSError as exc:
        return f'cannot read it ({exc.strerror})'
    if stat.S_ISREG(mode):
        return ''
    kind = 'a directory' if stat.S_ISDIR(mode) else 'a device, pipe or socket'
    return f'not a regular file ({kind})'


def number_text_hint(value: object) -> str:
    """For a value that should have been a number: ' (YAML reads 5e3 as text: ...)' if it is
    text with an exponent but no point (PyYAML follows YAML 1.1, whose floats need a point: 5e3
    is a string, 5.0e3 a float), else ''."""
    if isinstance(value, str) and _POINTLESS_FLOAT.fullmatch(value.strip()):
        return f' (YAML reads {value} as text: write it with a point, e.g. 5.0e3)'
    return ''


def yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML parse error in one line for a message: 'at line L, column C: what' (1-based; 'at
    an unknown place: what' when the parser gives none), with the parser's context."""
    mark = getattr(exc, 'problem_mark', None)
    at = (f'at line {mark.line + 1}, column {mark.column + 1}' if mark is not None
          else 'at an unknown place')
    what = ', '.join(part for part in (getattr(exc, 'context', None),
                                       getattr(exc, 'problem', None)) if part)
    return f'{at}: {what or " ".join(str(exc).split())}'
