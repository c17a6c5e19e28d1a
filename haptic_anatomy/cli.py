"""`haptic-anatomy`: the workstation's command-line tool.

Each subcommand lives in the module that does its work; that module provides
``add_arguments(parser)`` and ``run(args) -> int``; only the chosen subcommand's module is
imported, so the core stays free of ROS unless a ROS subcommand (demo, replay, recover) is run.
Bad input ends with its message on stderr and exit status 2, never a traceback; Ctrl-C ends
quietly with status 130, whether it comes during the subcommand module's import (importing rclpy
takes about 0.5 s) or during its run.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from soft_tissue_sim.errors import InputError

#: subcommand -> (module, one-line help)
SUBCOMMANDS = {
    'build-model': ('soft_tissue_sim.building.builder', 'build the mass-spring model of a scene'),
    'simulate': ('soft_tissue_sim.headless.simulate', 'drive the tool along a trajectory, no ROS graph'),
    'demo': ('haptic_anatomy.demo.demo', 'run the workstation (simulator, bridge, virtual device) on a '
             'scene and print a summary'),
    'replay': ('haptic_anatomy.replay', 'publish a session file on the ROS graph, as ros2 bag play'),
    'recover': ('msgs_util.session.recover', 'rewrite a cut-off or damaged session file as a complete one'),
    'resimulate': ('haptic_anatomy.resimulate', 're-run a session offline and compare its forces'),
    'grade': ('haptic_anatomy.grading.command', 'grade session files: JSON, HTML report, CSV'),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith('-')), None)
    try:
        parser = argparse.ArgumentParser(prog='haptic-anatomy',
                                         description=__doc__.splitlines()[0])
        sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
        module = None
        for name, (module_name, summary) in SUBCOMMANDS.items():
            command = sub.add_parser(name, help=summary, description=summary)
            if name == chosen:  # only the chosen subcommand's module is imported
                module = importlib.import_module(module_name)
                module.add_arguments(command)
        args = parser.parse_args(argv)
        return module.run(args)
    except InputError as exc:
        print(f'haptic-anatomy {chosen}: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
