"""A dead or hung bridge leaves no force on the device: the virtual device, pressing the default
scene's liver through the real simulator and bridge processes, is at zero force within 100 ms of
the bridge's last command after a SIGKILL or a SIGSTOP of the bridge; and the deadline the bridge
offers on its device outputs, which a driver may request, matches as DDS says."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.context import Context
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from support import spin_until
from test_bridge_dds import CONNECT_TIMEOUT, Probe, connect, run_for

from haptic_anatomy.demo.supervisor import _die_with_parent
from haptic_anatomy.simulator_node import default_scene
from haptic_bridge.bridge_node import HapticBridge
from haptic_bridge.virtual_device import VirtualDevice
from msgs_util.nodes import SPIN_TIMEOUT_S, STREAM_QOS, with_deadline
from soft_tissue_sim.building.builder import model_for_scene

REPO = Path(__file__).resolve().parents[1]
#: s, generous for a loaded 2-core machine: the simulator's start, discovery, the press
START_TIMEOUT = 180.0
#: N, a press that is clearly on the liver (the configured press holds about 0.16 N)
PRESSING = 0.1
#: s from the bridge's last command to zero applied force that the device must keep
ZERO_WITHIN = 0.1


def _spawn(args: list[str], log: Path) -> subprocess.Popen:
    """A child process that ends with this one, whatever ends it."""
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=log.open('w'),
                            stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)


def _end(child: subprocess.Popen) -> None:
    """SIGCONT and SIGINT, then SIGKILL if it does not end."""
    if child.poll() is None:
        child.send_signal(signal.SIGCONT)
        child.send_signal(signal.SIGINT)
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
    child.wait()


@pytest.fixture(scope='module')
def simulator(tmp_path_factory):
    """The simulator process on the default scene (model built here first, into the cache)."""
    model_for_scene(default_scene())
    log = tmp_path_factory.mktemp('simulator') / 'simulator.log'
    child = _spawn(['-m', 'haptic_anatomy.simulator_node', '--ros-args', '--params-file',
                    str(REPO / 'config' / 'simulator.yaml'), '-p', 'particles_rate:=0.0',
                    '-p', 'surfaces_rate:=0.0', '-p', 'diagnostics_rate:=0.0'], log)
    yield child, log
    _end(child)


@pytest.fixture
def device():
    """The virtual device of config/virtual_device.yaml (its press onto the liver through
    config/bridge.yaml, held for a minute), spun on its own thread."""
    context = Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file',
                                      str(REPO / 'config' / 'virtual_device.yaml')])
    executor = EventsExecutor(context=context)
    node = VirtualDevice(context=context, parameter_overrides=[
        Parameter('hold_time', value=60.0), Parameter('cycles', value=1)])
    executor.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    thread = threading.Thread(target=spin, name='virtual_device')
    thread.start()
    yield node
    stop.set()
    thread.join()
    executor.remove_node(node)
    node.destroy_node()
    executor.shutdown()
    rclpy.shutdown(context=context)


def _wait(condition, timeout: float) -> float | None:
    """Poll ``condition()`` every 5 ms until it is true: the longest gap between two polls (s),
    which shows how long this whole process was held up; None if ``timeout`` s passed first."""
    end = last = time.monotonic()
    end += timeout
    longest = 0.0
    while not condition():
        now = time.monotonic()
        longest, last = max(longest, now - last), now
        if now > end:
            return longest if condition() else None
        time.sleep(0.005)       # the device's thread needs the GIL more than this one
    return max(longest, time.monotonic() - last)


@pytest.mark.parametrize('sig', [signal.SIGKILL, signal.SIGSTOP], ids=['SIGKILL', 'SIGSTOP'])
def test_device_force_is_zero_within_100_ms_of_a_dead_bridge(simulator, device, sig, tmp_path):
    sim, sim_log = simulator
    log = tmp_path / 'bridge.log'
    bridge = _spawn(['-m', 'haptic_bridge.bridge_node', '--ros-args', '--params-file',
                     str(REPO / 'config' / 'bridge.yaml'), '-p', 'diagnostics_rate:=0.0'], log)
    try:
        def pressing():
            assert sim.poll() is None and bridge.poll() is None, \
                sim_log.read_text() + log.read_text()
            return np.linalg.norm(device.applied_force) > PRESSING
        assert _wait(pressing, START_TIMEOUT) is not None, \
            (device.applied_force, log.read_text(), sim_log.read_text())
        missed = device.deadlines_missed
        signalled = time.monotonic()
        bridge.send_signal(sig)
        held = _wait(lambda: not math.isnan(device.released_at)
                     and device.deadlines_missed > missed, 5.0)
        assert held is not None, device.applied_force
        last, zero = device.command_time, device.released_at
        print(f'\nbridge {sig.name}: applied force zero {(zero - last) * 1e3:.1f} ms after the '
              f'last command, {(zero - signalled) * 1e3:.1f} ms after the signal; this process '
              f'held up for {held * 1e3:.0f} ms at most')
        # on the device's own clock: from the last command's arrival to the first tick at zero.
        # A bridge stopped or killed at the wrong moment can hold the device's next publish of
        # its pose in Fast DDS for 1 s, with the GIL, so this whole process stops (a few runs in
        # a hundred, docs/workstation.md): the ramp then ends on the first tick after it.
        slack = held if held > 0.5 else 0.0
        assert zero - last <= ZERO_WITHIN + slack
        assert zero - signalled <= ZERO_WITHIN + slack + 0.05   # the last command came before
        time.sleep(0.3)
        assert device.command_time == last and not device.applied_force.any()
        if sig == signal.SIGSTOP:           # a hung bridge that comes back commands again
            bridge.send_signal(signal.SIGCONT)
            assert _wait(lambda: device.command_time > last, 10.0) is not None, log.read_text()
    finally:
        _end(bridge)


def test_the_offered_deadline_matches_a_longer_or_no_request_only():
    """The bridge offers 20 ms: a driver requesting 50 ms or no deadline gets its commands; one
    requesting 5 ms is incompatible (DEADLINE) and gets none."""
    context = Context()
    rclpy.init(context=context)
    executor = EventsExecutor(context=context)
    bridge = HapticBridge(context=context, parameter_overrides=[
        Parameter('diagnostics_rate', value=0.0)])
    probe = Probe(context)          # sends poses; its own servo_cf reader requests no deadline
    driver = Node('driver', context=context)
    got: dict[str, int] = {'5 ms': 0, '50 ms': 0}
    incompatible: dict[str, list] = {'5 ms': [], '50 ms': []}
    for name, deadline in (('5 ms', 0.005), ('50 ms', 0.05)):
        driver.create_subscription(
            WrenchStamped, 'servo_cf', lambda m, name=name: got.__setitem__(name, got[name] + 1),
            with_deadline(STREAM_QOS, deadline),
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=incompatible[name].append))
    nodes = [bridge, probe, driver]
    try:
        for node in nodes:
            executor.add_node(node)
        connect(executor, probe)
        assert spin_until(executor, lambda: incompatible['5 ms'], CONNECT_TIMEOUT)
        replies = run_for(executor, probe, 0.5)
        offered = bridge.get_parameter('command_deadline').value
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
    assert offered == 0.02
    assert len(replies) > 10 and got['50 ms'] > 10
    assert got['5 ms'] == 0 and not incompatible['50 ms']
    assert incompatible['5 ms'][0].last_policy_kind.name == 'RMW_QOS_POLICY_DEADLINE'
