"""``haptic-anatomy grade FILE... [--rubric R.yaml] [--out DIR]``: grade session files into
``<out>/<name>.json`` and ``.html``, named after each file (its stem; ``-2``, ``-3``... for
files of one name from several folders), and ``<out>/sessions.csv`` for several files.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from soft_tissue_sim.errors import InputError

from .grade import grade
from .output import report_name, sessions_csv, write_reports, write_text
from .rubric import default_rubric_path, load_rubric


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('files', nargs='+', metavar='FILE', help='session files (MCAP)')
    parser.add_argument('--rubric', default=None, metavar='RUBRIC.yaml',
                        help=f'rubric (default: {default_rubric_path()})')
    parser.add_argument('--out', default='.', metavar='DIR',
                        help='directory for <file stem>.json and .html (and sessions.csv for '
                             'several files; default: the current directory)')



def run(args: argparse.Namespace) -> int:
    rubric = load_rubric(default_rubric_path() if args.rubric is None else args.rubric)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f'{out}: cannot create the output directory: '
                         f'{exc.strerror or exc}') from None
    files: dict[Path, Path] = {}     # a file named twice is graded once
    for f in args.files:
        files.setdefault(Path(f).resolve(), Path(f))
    reports, failures, names = [], [], set()
    for path in files.values():
        try:
            graded = grade(path, rubric)
        except InputError as exc:
            failures.append(str(exc))
            continue
        report = graded.report
        name = stem = report_name(report)
        copies = 1
        while name in names:    # files of one name from several folders
            copies += 1
            name = f'{stem}-{copies}'
        names.add(name)
        json_path, html_path = write_reports(graded, out, name)
        reports.append(report)
        print(f'{path}: {"passed" if report["passed"] else "failed"} '
              f'({report["items_passed"]}/{report["items_evaluated"]} rubric items); report '
              f'{html_path}, data {json_path}'
              + (f'; {len(report["warnings"])} warnings' if report['warnings'] else ''))
    if len(files) > 1 and reports:
        csv_path = out / 'sessions.csv'
        write_text(csv_path, sessions_csv(reports))
        print(f'{len(reports)} sessions: {csv_path}')
    if failures:
        raise InputError('\n'.join(failures))
    return 0
