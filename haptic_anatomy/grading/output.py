"""Output of grading: the JSON report (deterministic, floats to :data:`DIGITS` significant
digits), the CSV of several sessions, and writing a graded session's JSON and HTML reports.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from soft_tissue_sim.errors import InputError

from .report import render_html, verdict
from .session import safe_name

if TYPE_CHECKING:
    from .grade import Graded

#: significant digits of the floats of the JSON report
DIGITS = 6


def rounded(value: Any) -> Any:
    """``value`` with every float to DIGITS significant digits (non-finite: None)."""
    if isinstance(value, float):
        return float(f'{value:.{DIGITS}g}') if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v) for v in value]
    return value



def report_json(report: dict[str, Any]) -> str:
    """The report as JSON text (deterministic)."""
    return json.dumps(report, indent=2, allow_nan=False) + '\n'


def _csv_row(report: dict[str, Any]) -> dict[str, Any]:
    row = {'session_id': report['session_id'], 'file': report['source']['file'],
           'passed': report['passed'], 'items_passed': report['items_passed'],
           'items_evaluated': report['items_evaluated'], 'duration_s': report['duration_s'],
           'physics_rate_hz': report['physics_rate_hz'],
           'real_time_factor': report['real_time_factor'],
           'peak_force_n': report['force']['peak_n'], 'mean_force_n': report['force']['mean_n'],
           'rms_force_n': report['force']['rms_n'], 'contact_time_s': report['contact']['time_s'],
           'contacts': report['contact']['contacts'],
           'path_length_m': report['tool']['path_length_m'],
           'mean_speed_m_s': report['tool']['mean_speed_m_s'],
           'max_speed_m_s': report['tool']['max_speed_m_s'],
           'smoothness_sparc': report['tool']['smoothness_sparc']}
    for organ, metrics in report['organs'].items():
        for key in ('contact_time_s', 'contacts', 'time_above_safe_s', 'max_indentation_m'):
            row[f'{organ}_{key}'] = metrics[key]
    for item in report['items']:
        name = f'{item["organ"]}_{item["item"]}' if 'organ' in item else item['item']
        row[f'item_{name}'] = verdict(item)
    return row


def sessions_csv(reports: Sequence[dict[str, Any]]) -> str:
    """CSV text, one row per report; organ and item columns (``item_[<organ>_]<item>``: pass,
    fail, n/a or empty, not evaluated) are the union over the sessions."""
    rows = [_csv_row(r) for r in reports]
    columns = list(dict.fromkeys(key for row in rows for key in row))
    out = io.StringIO()
    writer = csv.DictWriter(out, columns, lineterminator='\n')
    writer.writeheader()
    writer.writerows({k: '' if v is None else v for k, v in row.items()} for row in rows)
    return out.getvalue()


def write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path``; InputError naming it otherwise."""
    try:
        path.write_text(text, encoding='utf-8')
    except OSError as exc:
        raise InputError(f'{path}: cannot write: {exc.strerror or exc}') from None


def report_name(report: dict[str, Any]) -> str:
    """The name of a session's reports: the stem of its file (a session's recovered copy
    ``x.recovered.mcap`` keeps the session id of ``x.mcap``, not its name)."""
    return safe_name(Path(report['source']['file']).stem)


def write_reports(graded: Graded, out: Path, name: str | None = None) -> tuple[Path, Path]:
    """Write ``<out>/<name>.json`` and ``.html`` of a graded session (``name``: by default
    :func:`report_name`); returns their paths."""
    name = report_name(graded.report) if name is None else name
    json_path, html_path = out / f'{name}.json', out / f'{name}.html'
    write_text(json_path, report_json(graded.report))
    write_text(html_path, render_html(graded.report, graded.data))
    return json_path, html_path
