"""What every node of the workstation shares: QoS profiles, parameters, the intake of messages
(decode, refuse, count, warn), the spin loop, main().

Nodes are spun by an EventsExecutor through ``spin_once()`` in a loop (never its ``spin()``,
which hangs in this build; docs/workstation.md, "Executors"). :func:`run_node` is the one main()
of every node:

    def main(argv=None):
        return run_node(MyNode, argv, description='what the node does',
                        params_file='my_node.yaml')

Shutdown: rclpy's own signal handler invalidates the context before Python sees the
KeyboardInterrupt, after which nothing can be published. :func:`run_node` therefore installs plain
Python handlers (SIGINT and SIGTERM end the spin loop) and calls the node's ``before_shutdown()``,
if it has one, while the context is still valid: that is where the bridge sends its last zero
wrench.
"""
from __future__ import annotations

import argparse
import copy
import difflib
import math
import signal
import sys
import threading
import time
from typing import Any, Callable, Sequence

import rclpy
import rclpy.exceptions
import rclpy.utilities
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from soft_tissue_sim.errors import InputError

#: Streams at haptic rate (device pose, tool pose, wrenches, particles): newest sample only.
#: A best-effort subscription also matches reliable publishers.
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)

#: Commands to a device (the bridge's servo_cf and its adapters): newest sample only, reliable. A
#: reliable writer matches a reliable reader (what rclpy and rclcpp give for
#: ``create_subscription(type, topic, depth)``, and what ros2_control's
#: forward_command_controller asks for) and a best-effort one, toward which it behaves as best
#: effort; a best-effort writer matches best-effort readers only. With a history of one it never
#: blocks: a newer command replaces one not yet acknowledged (its cost: docs/workstation.md). The
#: bridge offers it with a QoS deadline (its ``command_deadline``, :func:`with_deadline`).
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

#: Static data published once (rest topology, workspace): late joiners still receive it.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: Events that must not be lost but may come late (diagnostics).
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

#: A stream a recording must hold in full (the feedback of each physics step, which re-simulation
#: replays): reliable, with a second of history at 1 kHz for a subscriber that falls behind, and
#: transient local, so that a recorder that joins up to a second late still gets every message.
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: A log of rare events that a late subscriber (the recorder) still needs in full.
EVENT_LOG_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def with_deadline(profile: QoSProfile, deadline_s: float) -> QoSProfile:
    """A copy of ``profile`` with a QoS deadline of ``deadline_s`` (s).

    A writer offers the deadline (a sample at least every ``deadline_s``), a reader requests one
    and gets a requested-deadline-missed event when it passes without a sample. DDS matches a
    reader that requests no deadline or one at least as long as the writer's; a reader that
    requests a shorter one (any, from a writer that offers none) is incompatible: it gets
    nothing, and both sides log "incompatible QoS ... DEADLINE" (rclpy's default callbacks).
    """
    profile = copy.copy(profile)
    profile.deadline = Duration(seconds=deadline_s)
    return profile


#: How long spin_once() waits: also the longest delay before a signal is acted on.
SPIN_TIMEOUT_S = 0.05

#: s from rclpy.init after which a new process has seen the nodes and endpoints that other
#: processes already have on its domain (localhost; measured: docs/workstation.md, "QoS").
DISCOVERY_SETTLE_S = 4.0


#: s between two warnings of the same kind
WARN_PERIOD_S = 1.0


class Intake:
    """Decode, refuse, count, warn: the messages one topic of a node brings, and why any is
    refused (each reason warned at most once per :data:`WARN_PERIOD_S`, each refusal counted).

    node : its logger warns; what : the message, as warnings name it ('device pose')
    verb : what a refused message becomes in the warning ('refused', 'ignored')
    """

    def __init__(self, node: Node, what: str, verb: str = 'refused') -> None:
        self.refused = 0                            # messages refused
        self._logger = node.get_logger()
        self._what, self._verb = what, verb
        self._warned: dict[str, float] = {}         # kind -> monotonic s of its last warning

    def decode(self, codec: Any, data: bytes,
               check_frame: bool = True) -> tuple[Any, int, str] | None:
        """``codec.decode(data)`` (a :class:`msgs_util.convert.StampedCodec`): (values, stamp
        ns, frame id), or None if refused: bytes that are not a message, or (``check_frame``) a
        frame id that is neither ``codec.frame_id`` nor empty (the caller takes an empty one as
        ``codec.frame_id``: :meth:`empty_frame`)."""
        try:
            values, stamp, frame = codec.decode(data)
        except InputError as exc:
            self.refuse(f'of {exc}', 'message')
            return None
        if check_frame and frame not in (codec.frame_id, ''):
            self.refuse(f'in frame {frame!r}, expected {codec.frame_id!r}', 'frame')
            return None
        return values, stamp, frame

    def empty_frame(self, frame_id: str) -> None:
        """Warn that a message with an empty frame id is taken as ``frame_id``."""
        self.warn('empty frame', f'{self._what} with an empty frame id: taken as {frame_id!r}')

    def refuse(self, problem: str, kind: str = '') -> None:
        """Count one refused message and warn '<what> <problem>: <verb>'; ``kind`` names the
        reason for the throttle (default: the problem itself)."""
        self.refused += 1
        self.warn(kind or problem, f'{self._what} {problem}: {self._verb}')

    def warn(self, kind: str, text: str) -> None:
        """Log ``text`` as a warning unless one of this ``kind`` was logged in the last
        :data:`WARN_PERIOD_S`."""
        now = time.monotonic()
        if now - self._warned.get(kind, -math.inf) >= WARN_PERIOD_S:
            self._warned[kind] = now
            self._logger.warning(text)


class ParameterError(InputError):
    """A node parameter that cannot be used; the message names the node and the parameter."""


def declare(node: Node, name: str, default: Any, description: str, *,
            low: float | None = None, high: float | None = None, step: int = 0,
            unit: str = '') -> Any:
    """Declare a read-only parameter with its description (and range for numbers); return its value.

    default : bool, int, float, str, or a list (use :func:`declare_vector` for one of floats);
        an empty list given as an override (``-p topics:=[]``, which has no element type and
        reaches rclpy as no value) is returned as an empty list
    low, high : inclusive range of an int or float parameter; rclpy refuses an override outside it
    step : for an int range, the allowed values are low + k * step (0: any)
    unit : appended to the description, e.g. 'm', 'N/s'
    """
    text = f'{description} [{unit}]' if unit else description
    descriptor = ParameterDescriptor(name=name, description=text, read_only=True)
    if isinstance(default, bool) or (low is None and high is None):
        pass
    elif isinstance(default, int):
        descriptor.integer_range = [
            IntegerRange(from_value=int(low), to_value=int(high), step=step)]
    elif isinstance(default, float):
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    value = node.declare_parameter(name, default, descriptor).value
    return list(value or []) if isinstance(default, list) else value


def declare_vector(node: Node, name: str, default: Sequence[float], description: str, *,
                   size: int = 3, unit: str = '') -> list[float]:
    """Declare a read-only float-array parameter of ``size`` finite entries; return it as a list.

    Raises ParameterError naming the parameter if the override has the wrong length or a
    non-finite entry.
    """
    value = declare(node, name, [float(v) for v in default], description, unit=unit)
    values = [float(v) for v in value]
    if len(values) != size or not all(math.isfinite(v) for v in values):
        raise ParameterError(f'{node.get_name()}: parameter {name!r} must be {size} finite '
                             f'numbers, got {list(value)!r}')
    return values


def undeclared_overrides(node: Node) -> dict[str, str]:
    """The parameters given to ``node`` (``-p``, ``--params-file``) that it does not declare,
    which rclpy ignores without a word: name -> the closest declared name ('' if none is
    close), e.g. {'tool_radus': 'tool_radius'}."""
    with node.handle:
        given = node.handle.get_parameters(Parameter)
    declared = node.list_parameters([], 0).names
    return {name: next(iter(difflib.get_close_matches(name, declared, n=1)), '')
            for name in sorted(given) if not node.has_parameter(name)}


class _NodeArgumentParser(argparse.ArgumentParser):
    """A node's parser: its ``--help`` ends with :func:`parameters_help` of the node's parameter
    file, looked up only when the help is shown."""

    def __init__(self, params_file: str, **kwargs) -> None:
        super().__init__(formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)
        self.params_file = params_file

    def format_help(self) -> str:
        self.epilog = parameters_help(self.params_file)
        return super().format_help()


def parameters_help(params_file: str) -> str:
    """How to give parameters to the node whose parameter file is ``config/<params_file>`` of the
    package: that file's path (the source tree's, else the installed share's:
    :func:`soft_tissue_sim.resources.share_path`), the ROS arguments, and
    ``ros2 param describe``, with the node name the file's first key gives."""
    import yaml

    from soft_tissue_sim.resources import PACKAGE, share_path
    path = share_path('config', params_file)
    try:
        node = next(iter(yaml.safe_load(path.read_text()) or {}), 'NODE')
    except (OSError, yaml.YAMLError):
        node = 'NODE'
    return (f'parameters (read-only: set at start-up) follow --ros-args:\n'
            f'  --ros-args --params-file FILE.yaml -p NAME:=VALUE ...\n'
            f'this node\'s parameter file, each parameter commented:\n  {path}\n'
            f'(installed in <prefix>/share/{PACKAGE}/config/; in a colcon workspace\n'
            f'install/{PACKAGE}/share/{PACKAGE}/config/{params_file})\n'
            f'each parameter of the running node, with its unit and range:\n'
            f'  ros2 param describe /{node} NAME')


def run_node(make_node: Callable[[], Node], argv: Sequence[str] | None = None, *,
             description: str = '', params_file: str) -> int:
    """The main() of a workstation node: init, spin until SIGINT/SIGTERM, clean shutdown.

    make_node : builds the node after rclpy.init (parameters come from ``--ros-args``)
    argv : full argument list including the program name (default: sys.argv)
    description : shown by ``--help``; the node takes no arguments of its own besides ROS ones
    params_file : the name of the node's parameter file in the package's ``config/``
        (``bridge.yaml``), which ``--help`` names with its path (:func:`parameters_help`)

    Returns the exit status: the node's ``exit_status`` attribute (0 if it has none) after a
    signal or external shutdown, 2 if the node refused its parameters (the message is printed,
    no traceback). A parameter given that the node does not declare (a typo) is logged as a
    warning naming the closest declared one: it may come from a parameters file shared with
    other nodes (``/**``), so it does not stop the node.
    """
    args = list(sys.argv if argv is None else argv)
    parser = _NodeArgumentParser(params_file, prog=args[0].rsplit('/', 1)[-1] if args else None,
                                 description=description)
    parser.parse_args(rclpy.utilities.remove_ros_args(args)[1:])
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    # The handler only sets a flag: an exception raised inside a callback would be swallowed by
    # the executor. The loop sees the flag within SPIN_TIMEOUT_S.
    signalled = threading.Event()
    previous = {sig: signal.signal(sig, lambda signum, frame: signalled.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        node = make_node()
        unknown = undeclared_overrides(node) if rclpy.ok() else {}
        for name, close in unknown.items():
            node.get_logger().warning(
                f'parameter {name!r} is not a parameter of this node: ignored'
                + (f' (did you mean {close!r}?)' if close else ''))
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not signalled.is_set():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
        return getattr(node, 'exit_status', 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        return getattr(node, 'exit_status', 0)
    except (InputError, rclpy.exceptions.InvalidParameterValueException,
            rclpy.exceptions.InvalidParameterTypeException) as exc:
        print(f'{parser.prog}: error: {exc}', file=sys.stderr)
        return 2
    finally:
        for sig in previous:  # a second signal must not cut the last messages short
            signal.signal(sig, signal.SIG_IGN)
        if node is not None:
            before_shutdown = getattr(node, 'before_shutdown', None)
            if before_shutdown is not None and rclpy.ok():
                before_shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
