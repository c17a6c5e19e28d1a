"""The HTML report of a graded session: one self-contained page (no external URL, no script).

Tables of the JSON report of :mod:`.grade` (summary, organs, rubric items, warnings) and four
plots, drawn with matplotlib's Agg canvas (object API: no pyplot state) and embedded as base64
PNG: the force on the hand over time with each organ's safe threshold, the contact timeline per
organ, the tool path in two orthogonal projections over the organs at rest, and the organs'
deformed surfaces at the moment of peak force with the tool's position.
"""
from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

#: At most this many points per plotted line (envelopes and strides of longer series).
PLOT_POINTS = 4000
#: Direction of the light of the 3D picture (scene frame: from anterior, superior, right).
LIGHT = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])


@dataclass
class ReportData:
    """What the plots show (SI units, times in s from the session's first physics step).

    time_s, force_n : (n,) step times and |F| (N); safe_force_n : organ -> threshold (N)
    organ_names : k names; organ_colors : (k, 4) RGBA in [0, 1]
    contact_intervals : organ -> [(start, end)] s, its contacts
    tool_path : pieces of (times (m,) s, filtered positions (m, 3) m, scene frame)
    rest_positions : (p, 3) m, rest_organs : (p,) organ index of each particle
    peak_time_s : time of the peak force; peak_frame_time_s : time of the particle frame drawn
    peak_surfaces : per organ (t, 3, 3) m, its triangles' corners in that frame
    peak_tool_position : (3,) m, the tool at the peak
    """
    time_s: np.ndarray
    force_n: np.ndarray
    safe_force_n: dict[str, float]
    organ_names: Sequence[str]
    organ_colors: np.ndarray
    contact_intervals: dict[str, list[tuple[float, float]]]
    tool_path: list[tuple[np.ndarray, np.ndarray]]
    rest_positions: np.ndarray
    rest_organs: np.ndarray
    peak_time_s: float
    peak_frame_time_s: float
    peak_surfaces: list[np.ndarray]
    peak_tool_position: np.ndarray


def _png(figure: Figure) -> str:
    """The figure as a data URI of a PNG (no metadata: no matplotlib URL in the file)."""
    FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format='png', dpi=100, metadata={'Software': None})
    return 'data:image/png;base64,' + base64.b64encode(buffer.getvalue()).decode('ascii')


def _envelope(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At most PLOT_POINTS points of a long series: the maximum of each bin (peaks survive)."""
    if len(t) <= PLOT_POINTS:
        return t, y
    starts = np.linspace(0, len(t), PLOT_POINTS, endpoint=False).astype(np.int64)
    return t[starts], np.maximum.reduceat(y, starts)


def force_plot(data: ReportData) -> str:
    """|F| over time with the organs' safe thresholds and the peak marked."""
    figure = Figure(figsize=(9, 3.2), layout='constrained')
    ax = figure.add_subplot()
    t, f = _envelope(data.time_s, data.force_n)
    ax.plot(t, f, color='black', lw=0.8, label='|F| on the hand')
    for o, name in enumerate(data.organ_names):
        if name in data.safe_force_n:
            ax.axhline(data.safe_force_n[name], color=data.organ_colors[o], ls='--', lw=1.2,
                       label=f'safe force, {name}')
    ax.axvline(data.peak_time_s, color='tab:red', lw=0.8, alpha=0.6, label='peak')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('force (N)')
    ax.set_xlim(0, max(float(data.time_s[-1]), 1e-3))
    ax.set_ylim(bottom=0)
    ax.legend(loc='upper right', fontsize=8)
    ax.grid(alpha=0.3)
    return _png(figure)


def contact_plot(data: ReportData) -> str:
    """One row per organ: its contacts as bars."""
    names = list(data.organ_names)
    figure = Figure(figsize=(9, 0.6 + 0.45 * len(names)), layout='constrained')
    ax = figure.add_subplot()
    for o, name in enumerate(names):
        spans = [(a, max(b - a, 1e-3)) for a, b in data.contact_intervals.get(name, [])]
        ax.broken_barh(spans, (o - 0.35, 0.7), facecolors=data.organ_colors[o])
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.invert_yaxis()
    ax.set_xlim(0, max(float(data.time_s[-1]), 1e-3))
    ax.set_xlabel('time (s)')
    ax.grid(axis='x', alpha=0.3)
    return _png(figure)


def path_plot(data: ReportData) -> str:
    """The tool path in the coronal (x-z) and axial (x-y) planes of the scene, over the organs
    at rest (their particles, in their colours)."""
    figure = Figure(figsize=(9, 4.2), layout='constrained')
    total = sum(len(t) for t, _ in data.tool_path)
    stride = max(1, total // PLOT_POINTS)
    views = ((0, 2, 'x, patient right (m)', 'z, superior (m)', 'coronal (from anterior)'),
             (0, 1, 'x, patient right (m)', 'y, anterior (m)', 'axial (from superior)'))
    rest = data.rest_positions[::max(1, len(data.rest_positions) // 6000)]
    organs = data.rest_organs[::max(1, len(data.rest_positions) // 6000)]
    for column, (i, j, xlabel, ylabel, title) in enumerate(views):
        ax = figure.add_subplot(1, 2, column + 1)
        ax.scatter(rest[:, i], rest[:, j], s=2, c=data.organ_colors[organs], alpha=0.25,
                   linewidths=0)
        for k, (_, p) in enumerate(data.tool_path):
            p = np.vstack([p[::stride], p[-1:]])
            ax.plot(p[:, i], p[:, j], color='black', lw=0.8,
                    label='tool path' if k == 0 else None)
        if data.tool_path:
            start = data.tool_path[0][1][0]
            ax.plot(start[i], start[j], 'o', color='tab:green', ms=5, label='start')
        ax.plot(data.peak_tool_position[i], data.peak_tool_position[j], 'x', color='tab:red',
                ms=8, mew=2, label='at peak force')
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    return _png(figure)


def peak_picture(data: ReportData) -> str:
    """The organs' surfaces at the particle frame nearest the peak force (Lambert-shaded, in
    their colours, one collection so that they hide each other correctly), seen from anterior
    right above, with the tool's position drawn over them."""
    figure = Figure(figsize=(7, 6), layout='constrained')
    ax = figure.add_subplot(projection='3d', computed_zorder=False)
    shown = [o for o, triangles in enumerate(data.peak_surfaces) if len(triangles)]
    tool = data.peak_tool_position
    points = [tool[None]]
    if shown:
        triangles = np.concatenate([data.peak_surfaces[o] for o in shown])
        organ = np.concatenate([np.full(len(data.peak_surfaces[o]), o) for o in shown])
        normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
        length = np.maximum(np.linalg.norm(normals, axis=1), 1e-30)
        shade = 0.35 + 0.65 * np.abs(normals @ LIGHT / length)
        colors = np.clip(data.organ_colors[organ, :3] * shade[:, None], 0, 1)
        ax.add_collection3d(Poly3DCollection(triangles, facecolors=colors, edgecolors='none',
                                             zorder=1))
        points.append(triangles.reshape(-1, 3))
    ax.scatter(*tool, color='black', s=60, marker='o', depthshade=False, zorder=5)
    handles = [Patch(color=data.organ_colors[o][:3], label=data.organ_names[o]) for o in shown]
    handles.append(Line2D([], [], color='black', marker='o', ls='none', label='tool'))
    points = np.concatenate(points)
    low, high = points.min(axis=0) - 1e-3, points.max(axis=0) + 1e-3
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.set_box_aspect(high - low)
    ax.view_init(elev=25, azim=60)
    ax.set_xlabel('x right (m)')
    ax.set_ylabel('y anterior (m)')
    ax.set_zlabel('z superior (m)')
    ax.set_title(f'peak force at {data.peak_time_s:.3f} s (particles at '
                 f'{data.peak_frame_time_s:.3f} s)', fontsize=10)
    ax.legend(handles=handles, loc='upper left', fontsize=8)
    return _png(figure)


# --- page ----------------------------------------------------------------------------------------

def _fmt(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    """A value of the JSON report for a table cell (None: a dash)."""
    if value is None:
        return '&ndash;'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f'{value * scale:.{digits}f}'
    return html.escape(str(value))


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = ''.join(f'<th>{h}</th>' for h in header)
    body = ''.join('<tr>' + ''.join(f'<td>{c}</td>' for c in row) + '</tr>' for row in rows)
    return f'<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def verdict(item: dict[str, Any]) -> str | None:
    """'pass', 'fail', 'n/a' (not applicable) or None (not evaluated) of a report's item."""
    if not item['applicable']:
        return 'n/a'
    return None if item['passed'] is None else 'pass' if item['passed'] else 'fail'


def _verdict(word: str | None) -> str:
    """A verdict ('pass', 'fail', 'n/a' or None: not evaluated) as HTML."""
    if word in ('pass', 'fail'):
        return f'<span class="{word}">{word}</span>'
    return f'<span class="na">{word or "not evaluated"}</span>'


_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 980px; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
th { background: #f0f0f0; }
.pass { color: #1a7f37; font-weight: bold; }
.fail { color: #c62828; font-weight: bold; }
.na { color: #777; }
img { max-width: 100%; }
"""


def render_html(report: dict[str, Any], data: ReportData) -> str:
    """The whole page of one graded session (``report``: the JSON report of :mod:`.grade`)."""
    e = html.escape
    force, tool, contact = report['force'], report['tool'], report['contact']
    summary = _table(('quantity', 'value'), [
        ('duration (s)', _fmt(report['duration_s'], digits=2)),
        ('physics steps / particle frames', f'{report["physics_steps"]} / '
                                            f'{report["particle_frames"]}'),
        ('physics rate reached / configured (Hz), real-time factor',
         f'{_fmt(report["physics_rate_hz"], digits=1)} / '
         f'{_fmt(report["physics_target_hz"], digits=1)}, '
         f'{_fmt(report["real_time_factor"], digits=3)}'),
        ('contact time (s)', _fmt(contact['time_s'], digits=2)),
        ('contacts', _fmt(contact['contacts'])),
        ('peak force (N), at (s)', f'{_fmt(force["peak_n"])}, {_fmt(force["peak_time_s"])}'),
        ('mean / RMS force, whole session (N)', f'{_fmt(force["mean_n"])} / '
                                                f'{_fmt(force["rms_n"])}'),
        ('mean / RMS force, in contact (N)', f'{_fmt(force["contact_mean_n"])} / '
                                             f'{_fmt(force["contact_rms_n"])}'),
        ('tool path length (m)', _fmt(tool['path_length_m'])),
        ('tool speed, mean / max (m/s)', f'{_fmt(tool["mean_speed_m_s"])} / '
                                         f'{_fmt(tool["max_speed_m_s"])}'),
        ('smoothness (SPARC, 0 = smoothest), movements',
         f'{_fmt(tool["smoothness_sparc"], digits=2)}, {tool["movements"]}'),
        ('simulator events', e(', '.join(f'{k}: {v}' for k, v in report['events'].items()))
         or 'none'),
    ])
    organs = _table(
        ('organ', 'contact time (s)', 'contacts', 'safe force (N)', 'time above safe (s)',
         'max indentation (mm)'),
        [(e(name), _fmt(m['contact_time_s'], digits=2), _fmt(m['contacts']),
          _fmt(m['safe_force_n'], digits=2), _fmt(m['time_above_safe_s'], digits=3),
          _fmt(m['max_indentation_m'], scale=1000.0, digits=2))
         for name, m in report['organs'].items()])
    items = _table(('rubric item', 'value', 'limit', 'result'),
                   [(e(i['text']), _fmt(i['value']), f'{e(i["comparison"])} {_fmt(i["limit"])}',
                     _verdict(verdict(i))) for i in report['items']]) if report['items'] \
        else '<p>The rubric has no items.</p>'
    warnings = ('<ul>' + ''.join(f'<li>{e(w)}</li>' for w in report['warnings']) + '</ul>'
                if report['warnings'] else '<p>None.</p>')
    session = report['session']
    figures = [('Force on the hand', force_plot(data)),
               ('Contact per organ', contact_plot(data)),
               ('Tool path (scene frame)', path_plot(data)),
               ('Organs at the peak force', peak_picture(data))]
    plots = ''.join(f'<h2>{title}</h2><img alt="{e(title)}" src="{uri}">'
                    for title, uri in figures)
    overall = _verdict('pass' if report['passed'] else 'fail')
    not_applicable = sum(not i['applicable'] for i in report['items'])
    counted = f'{report["items_passed"]}/{report["items_evaluated"]} rubric items' + (
        f'; {not_applicable} not applicable' if not_applicable else '')
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>Session {e(report['session_id'])}</title><style>{_STYLE}</style></head>
<body>
<h1>Session {e(report['session_id'])}: {overall}
({counted})</h1>
<p>File {e(report['source']['file'])}; software {_fmt(session['software_version'] or None)};
model {_fmt(session['model_hash'][:12] or None)}; scene {_fmt(session['scene_attachment'] or None)};
rubric {e(report['rubric']['name'])}; graded by haptic_anatomy {e(report['grader_version'])}.</p>
<h2>Summary</h2>{summary}
<h2>Organs</h2>{organs}
<h2>Rubric</h2>{items}
<h2>Warnings</h2>{warnings}
{plots}
</body></html>
"""
