"""Rubrics of grading: loading and validating a rubric YAML file (the schema is in
``config/rubric.yaml``), and judging a graded session's rubric items.

Units are SI: forces in N, times in s; SPARC is dimensionless (<= 0).
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from soft_tissue_sim.errors import InputError, number_text_hint, yaml_problem
from soft_tissue_sim.resources import share_path

from .output import rounded

#: s, the contact debounce of a rubric that sets none
DEFAULT_DEBOUNCE_S = 0.05


class RubricError(InputError):
    """A rubric file that is missing or invalid; the message names the file and the field."""


@dataclass(frozen=True)
class OrganRule:
    """Rubric of one organ: safe force (N), longest time above it (s), least contact time (s);
    None where the rubric sets none."""
    safe_force_n: float | None = None
    max_time_above_safe_s: float | None = None
    min_contact_s: float | None = None


@dataclass(frozen=True)
class Rubric:
    """A validated rubric (:func:`load_rubric`; the schema is in ``config/rubric.yaml``)."""
    name: str
    sha256: str
    contact_debounce_s: float = DEFAULT_DEBOUNCE_S
    max_duration_s: float | None = None
    max_peak_force_n: float | None = None
    min_smoothness_sparc: float | None = None
    organs: dict[str, OrganRule] = field(default_factory=dict)


_RUBRIC_KEYS = ('name', 'contact_debounce_s', 'max_duration_s', 'max_peak_force_n',
                'min_smoothness_sparc', 'organs')
_ORGAN_KEYS = ('safe_force_n', 'max_time_above_safe_s', 'min_contact_s')


def default_rubric_path() -> Path:
    """The package's ``config/rubric.yaml`` (:func:`~soft_tissue_sim.resources.share_path`)."""
    return share_path('config', 'rubric.yaml')


def _number(path: Path, where: str, value: Any, *, low: float = -math.inf,
            high: float = math.inf, above: bool = False) -> float:
    """A finite number in [low, high] (in (low, high] if ``above``); RubricError otherwise."""
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(value) and (value > low if above else value >= low)
          and value <= high)
    if not ok:
        bounds = ([f'{">" if above else ">="} {low:g}'] if low > -math.inf else []) + (
            [f'<= {high:g}'] if high < math.inf else [])
        raise RubricError(f'{path}: {where}: must be a number {" and ".join(bounds)}, got '
                          f'{value!r}{number_text_hint(value)}')
    return float(value)


def _unknown(path: Path, where: str, keys, allowed: Sequence[str]) -> None:
    extra = sorted(str(k) for k in keys if k not in allowed)
    if extra:
        raise RubricError(f'{path}: {where}unknown field{"s" if len(extra) > 1 else ""} '
                          f'{", ".join(extra)} (known: {", ".join(allowed)})')


def load_rubric(path: str | os.PathLike) -> Rubric:
    """Read and validate a rubric YAML file; RubricError naming the file and field otherwise."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise RubricError(f'{path}: no such rubric file') from None
    except OSError as exc:
        raise RubricError(f'{path}: cannot read the rubric: {exc.strerror or exc}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RubricError(f'{path}: not valid YAML {yaml_problem(exc)}') from None
    if not isinstance(data, dict):
        raise RubricError(f'{path}: a rubric is a mapping of fields, got '
                          f'{"an empty file" if data is None else type(data).__name__}')
    _unknown(path, '', data, _RUBRIC_KEYS)
    name = data.get('name', path.stem)
    if not isinstance(name, str):
        raise RubricError(f'{path}: name: must be text, got {name!r}')

    def optional(key: str, **bounds) -> float | None:
        return None if data.get(key) is None else _number(path, key, data[key], **bounds)

    organs_data = data.get('organs') or {}
    if not isinstance(organs_data, dict):
        raise RubricError(f'{path}: organs: must map organ names to their rules, got '
                          f'{type(organs_data).__name__}')
    organs = {}
    for organ, rule in organs_data.items():
        where = f'organs.{organ}'
        if not isinstance(rule, dict):
            raise RubricError(f'{path}: {where}: must be a mapping of '
                              f'{", ".join(_ORGAN_KEYS)}, got {rule!r}')
        _unknown(path, f'{where}: ', rule, _ORGAN_KEYS)
        values = {key: None if rule.get(key) is None else
                  _number(path, f'{where}.{key}', rule[key], low=0.0, above=key == 'safe_force_n')
                  for key in _ORGAN_KEYS}
        if values['max_time_above_safe_s'] is not None and values['safe_force_n'] is None:
            raise RubricError(f'{path}: {where}.max_time_above_safe_s: needs '
                              f'{where}.safe_force_n')
        organs[str(organ)] = OrganRule(**values)
    debounce = optional('contact_debounce_s', low=0.0)
    return Rubric(name=name, sha256=hashlib.sha256(text).hexdigest(),
                  contact_debounce_s=DEFAULT_DEBOUNCE_S if debounce is None else debounce,
                  max_duration_s=optional('max_duration_s', low=0.0, above=True),
                  max_peak_force_n=optional('max_peak_force_n', low=0.0, above=True),
                  min_smoothness_sparc=optional('min_smoothness_sparc', high=0.0),
                  organs=organs)



def _item(item: str, value: float | None, limit: float, at_most: bool, text: str,
          organ: str | None = None, applicable: bool = True) -> dict[str, Any]:
    """One rubric item, judged on the value as the report gives it (rounded: a sum of 300 steps
    of 1 ms is 0.30000000000000004 s, and must pass a limit of 0.3 s). ``passed`` is None for
    an item not evaluated (its value is None) and for one not applicable (about an organ the
    session does not have)."""
    value = rounded(value) if applicable else None
    passed = None if value is None else bool(value <= limit if at_most else value >= limit)
    entry = {'item': item} if organ is None else {'item': item, 'organ': organ}
    entry.update({'value': value, 'limit': limit, 'comparison': '<=' if at_most else '>=',
                  'passed': passed, 'applicable': applicable, 'text': text})
    return entry


def evaluated(items: list[dict[str, Any]]) -> list[bool]:
    """The verdicts of the items that count: applicable and evaluated."""
    return [i['passed'] for i in items if i['applicable'] and i['passed'] is not None]


def rubric_items(rubric: Rubric, duration: float, peak: float, smoothness: float | None,
                 organs: dict[str, dict[str, Any]], warnings: list[str]
                 ) -> list[dict[str, Any]]:
    """The rubric's items judged on a session's duration (s), peak force (N), smoothness
    (SPARC, None without a movement) and organ metrics (organ -> the report's organ entry);
    an item about an organ not in ``organs`` is not applicable. Appends to ``warnings`` what
    could not be judged."""
    items = []
    if rubric.max_duration_s is not None:
        items.append(_item('duration', duration, rubric.max_duration_s, True,
                           f'session at most {rubric.max_duration_s:g} s'))
    if rubric.max_peak_force_n is not None:
        items.append(_item('peak_force', peak, rubric.max_peak_force_n, True,
                           f'peak force at most {rubric.max_peak_force_n:g} N'))
    if rubric.min_smoothness_sparc is not None:
        items.append(_item('smoothness', smoothness, rubric.min_smoothness_sparc, False,
                           f'smoothness (SPARC) at least {rubric.min_smoothness_sparc:g}'))
        if smoothness is None:
            warnings.append('smoothness not evaluated: the tool made no movement')
    for organ, rule in rubric.organs.items():
        metrics = organs.get(organ)
        present = metrics is not None
        if not present:
            warnings.append(f'the rubric names organ {organ}, which is not in this session '
                            '(its items are not applicable)')
        if rule.max_time_above_safe_s is not None:
            items.append(_item(
                'time_above_safe_force', metrics['time_above_safe_s'] if present else None,
                rule.max_time_above_safe_s, True,
                f'{organ}: at most {rule.max_time_above_safe_s:g} s above '
                f'{rule.safe_force_n:g} N', organ, present))
        if rule.min_contact_s is not None:
            items.append(_item('contact_time', metrics['contact_time_s'] if present else None,
                               rule.min_contact_s, False,
                               f'{organ}: at least {rule.min_contact_s:g} s in contact', organ,
                               present))
    return items


