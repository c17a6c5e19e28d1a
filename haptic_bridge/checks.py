"""Checks of configuration values, one way for every part of the workstation: a number out of
its range or a value not among its choices is refused with an error of the caller's class (an
:class:`~soft_tissue_sim.errors.InputError`) whose message names the value ('scale must be a
positive number, got 0.0').

Pure Python, no ROS: the device mapping, the safety limits and the virtual device's pattern and
hand check their values with these wherever they are built (a node, re-simulation, a test); a node
adds its name and the parameter's (``name`` = 'session_recorder: parameter compression').
"""
from __future__ import annotations

import math
from typing import Any, Iterable

from soft_tissue_sim.errors import InputError


def check_number(error: type[InputError], name: str, value: float, *, positive: bool = True,
                 finite: bool = True) -> float:
    """``value`` as a float if it is > 0 (``positive``) or >= 0, and finite (``finite``: inf
    allowed otherwise); else raise ``error`` naming ``name``. NaN is always refused."""
    value = float(value)
    ok = (value > 0 if positive else value >= 0) and (math.isfinite(value) or not finite)
    if not ok:
        bound = 'a positive number' if positive else 'a number >= 0'
        raise error(f'{name} must be {bound}{"" if finite else " (or inf)"}, got {value}')
    return value


def check_choice(error: type[InputError], name: str, value: Any, choices: Iterable[Any]) -> Any:
    """``value`` if it is one of ``choices``; else raise ``error`` naming ``name``."""
    choices = list(choices)
    if value not in choices:
        raise error(f'{name} must be one of {", ".join(map(str, choices))}, not {value!r}')
    return value
