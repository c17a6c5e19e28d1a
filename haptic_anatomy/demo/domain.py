"""The demo's ROS domain: an rclpy context of this process on it (localhost discovery), and
what other processes have there (a domain in use is refused).
"""
from __future__ import annotations

import os
import time

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from msgs_util.nodes import DISCOVERY_SETTLE_S
from soft_tissue_sim.errors import InputError

#: The default ROS domain is DEFAULT_DOMAINS[pid % len(DEFAULT_DOMAINS)].
DEFAULT_DOMAINS = range(1, 101)
#: s to wait, once a topic of another process is seen, for the name of a node (node names come
#: after the topics; a plain DDS participant has none)
DOMAIN_SETTLE_S = 1.0
#: names of another graph's nodes and topics given in the refusal of a domain in use
DOMAIN_LISTED = 6


def domain_users(domain_id: int) -> tuple[list[str], list[str]]:
    """What other processes have on ROS domain ``domain_id`` (localhost discovery): the full
    names of their nodes and the topics where they have a publisher or subscription, each
    sorted; both empty if nothing showed up within DISCOVERY_SETTLE_S of discovery. Once a topic is
    seen it returns as soon as a node name is, within DOMAIN_SETTLE_S."""
    start = time.monotonic()
    context = ros_context(domain_id)
    node = Node(f'demo_domain_check_{os.getpid()}', context=context)
    own = (node.get_name(), node.get_namespace())
    try:
        deadline = start + DISCOVERY_SETTLE_S
        while True:
            nodes, topics = _graph_of_others(node, own)
            if nodes or time.monotonic() >= deadline:
                return nodes, topics
            if topics:
                deadline = min(deadline, time.monotonic() + DOMAIN_SETTLE_S)
            time.sleep(0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def check_domain_free(domain_id: int) -> None:
    """InputError naming what another process has on ROS domain ``domain_id`` (its nodes and
    topics, at most DOMAIN_LISTED of each), if anything (:func:`domain_users`)."""
    found = {kind: names for kind, names in zip(('nodes', 'topics'), domain_users(domain_id))
             if names}
    if found:
        shown = '; '.join(f'{kind} {", ".join(names[:DOMAIN_LISTED])}'
                          + (f' and {len(names) - DOMAIN_LISTED} more'
                             if len(names) > DOMAIN_LISTED else '')
                          for kind, names in found.items())
        raise InputError(f'ROS domain {domain_id} is in use by another process ({shown}): its '
                          f'device poses and forces would mix with the demo\'s; choose a free '
                          f'domain with --domain-id N (e.g. --domain-id {domain_id % 100 + 1})')


def _graph_of_others(node: Node, own: tuple[str, str]) -> tuple[list[str], list[str]]:
    """Nodes (full names) and topics (with an endpoint of a node that is not ``own``), sorted."""
    nodes = sorted(f'{namespace.rstrip("/")}/{name}'
                   for name, namespace in node.get_node_names_and_namespaces()
                   if (name, namespace) != own)
    topics = sorted(topic for topic, _ in node.get_topic_names_and_types()
                    if any((e.node_name, e.node_namespace) != own
                           for e in node.get_publishers_info_by_topic(topic)
                           + node.get_subscriptions_info_by_topic(topic)))
    return nodes, topics


def ros_context(domain_id: int) -> Context:
    """An initialised rclpy context of this process on ``domain_id``, localhost discovery, with
    no signal handlers (this process handles SIGINT and SIGTERM itself)."""
    os.environ.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    return context
