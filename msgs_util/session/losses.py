"""Messages a recorder lost: gaps in the publishers' sequence numbers, and the record of them.

Every DDS publisher numbers the messages it writes 1, 2, 3, ...; the recorder gets each
message's number (``publication_sequence_number`` of rclpy's message info) and counts a jump as
lost messages (:class:`TopicLosses`). rclpy (Jazzy) does not say which publisher sent a message
(the publisher's GID is not in its message info: ros2/rclpy#1465), so the messages of a topic are
attributed to publishers by their numbers alone:

- a message whose number is one more than a publisher's last continues that publisher;
- else, if the topic has more publishers than it has shown (a publisher that appeared), or if
  the number is not above any publisher's last (a publisher restarted: it counts from 1 again),
  it is the first of a new publisher; the publisher seen least recently is retired when that
  makes more than the topic has;
- else it continues, after a gap, the publisher whose last number is the largest below it.

This is exact for one publisher at a time, restarts included, and for several whose messages
arrive without gaps; a gap while a matched publisher has not sent anything yet is taken for that
publisher's first message. Messages before a publisher's first received one (before the
recording, or before the subscription matched) are not counted.

The recorder stores the counts in a ``haptic_anatomy_losses`` metadata record (:func:`record`;
the last record of the name holds): topic -> JSON ``{"lost": N, "gaps": G, "publishers":
[{"first", "last", "received", "gaps", "lost"}, ...]}``; :func:`parse_record` reads it back.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Callable, Mapping, NamedTuple


@dataclass
class PublisherLosses:
    """What one publisher's sequence numbers show: its first and last received numbers, the
    messages received, the gaps and the messages in them."""
    first: int
    last: int
    received: int = 1
    gaps: int = 0
    lost: int = 0


class TopicLosses:
    """The gaps of one topic, per publisher (see the module docstring). ``publishers``: every
    publisher seen, in order of appearance (retired ones included)."""

    def __init__(self) -> None:
        self.publishers: list[PublisherLosses] = []
        self._active: list[PublisherLosses] = []     # most recently seen last

    @property
    def lost(self) -> int:
        """Messages lost, over all publishers."""
        return sum(p.lost for p in self.publishers)

    @property
    def gaps(self) -> int:
        """Gaps (jumps in a publisher's sequence numbers), over all publishers."""
        return sum(p.gaps for p in self.publishers)

    def add(self, sequence: int, publisher_count: Callable[[], int]) -> int:
        """Account one received message of publication sequence number ``sequence``;
        ``publisher_count()``: the publishers the subscription matches now (asked only when the
        message continues no publisher). Returns the messages lost just before it (0: none)."""
        active = self._active
        publisher = active[-1] if active else None
        if publisher is not None and publisher.last + 1 == sequence:   # the usual case, first
            publisher.last = sequence
            publisher.received += 1
            return 0
        for i in range(len(active) - 2, -1, -1):
            publisher = active[i]
            if publisher.last + 1 == sequence:
                publisher.last = sequence
                publisher.received += 1
                active.append(active.pop(i))
                return 0
        below = [p for p in active if p.last < sequence]
        count = publisher_count()
        if not below or len(active) < count:
            publisher = PublisherLosses(sequence, sequence)
            self.publishers.append(publisher)
            active.append(publisher)
            del active[:max(0, len(active) - max(count, 1))]   # the least recently seen
            return 0
        publisher = max(below, key=lambda p: p.last)
        lost = sequence - publisher.last - 1
        publisher.gaps += 1
        publisher.lost += lost
        publisher.last = sequence
        publisher.received += 1
        active.remove(publisher)
        active.append(publisher)
        return lost


def record(topics: Mapping[str, TopicLosses]) -> dict[str, str]:
    """The ``haptic_anatomy_losses`` metadata record of these topics (topic -> JSON)."""
    return {topic: json.dumps({'lost': t.lost, 'gaps': t.gaps,
                               'publishers': [asdict(p) for p in t.publishers]})
            for topic, t in topics.items()}


class RecordedLoss(NamedTuple):
    """What a recorder found lost of one topic: messages, gaps, publishers seen."""
    lost: int
    gaps: int
    publishers: int


def parse_record(metadata: Mapping[str, str],
                 on_problem: Callable[[str], None]) -> dict[str, RecordedLoss]:
    """topic -> its losses, from a ``haptic_anatomy_losses`` record; a topic whose value is not
    what :func:`record` writes is reported to ``on_problem`` and left out."""
    found = {}
    for topic, text in metadata.items():
        try:
            value = json.loads(text)
            loss = RecordedLoss(value['lost'], value['gaps'], len(value['publishers']))
            if not all(type(v) is int and v >= 0 for v in loss):
                raise ValueError('counts that are not integers >= 0')
        except (ValueError, KeyError, TypeError) as exc:
            on_problem(f'the recorder\'s loss record of {topic} does not read ({exc!r}); '
                       'ignored')
            continue
        found[topic] = loss
    return found
