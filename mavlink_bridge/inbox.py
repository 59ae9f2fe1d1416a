"""The messages waiting for the master's thread, kept apart per source so that no source
can starve another.

Each source (a peer's address on a UDP link, the link itself on a byte stream: system
and component ids cost nothing to forge, a source address does) has a lane: a FIFO of
its control messages (commands, mode changes, parameter writes, the mission protocol),
at most ``lane_size``, and a slot per stream message (setpoints, the joystick) holding
only the latest one. The master's thread takes one item from each lane in turn (round
robin), a lane's FIFO in arrival order before its slots. At most ``max_sources`` lanes
exist; a lane disappears once empty. When a new source finds every lane in use, the
longest lane is dropped (among the longest, the one that took the most items: a flooding
source's, not that of a ground station that sends a command now and then). So the inbox
holds at most ``max_sources * (lane_size + slots)`` items whatever arrives, and a message
refused for a full lane is refused before it is decoded.
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque


class _Lane:
    __slots__ = ("fifo", "latest", "arrivals")

    def __init__(self):
        self.fifo: deque = deque()
        self.latest: dict = {}
        self.arrivals = 0

    def __len__(self) -> int:
        return len(self.fifo) + len(self.latest)


class Inbox:
    def __init__(self, max_sources: int = 32, lane_size: int = 64):
        self.max_sources, self.lane_size = max_sources, lane_size
        self._lanes: OrderedDict = OrderedDict()  # source -> _Lane, in serving order
        self._lock = threading.Lock()
        self.dropped = 0  # items lost with an evicted lane
        self.evictions = 0

    def __len__(self) -> int:
        with self._lock:
            return sum(len(lane) for lane in self._lanes.values())

    def room(self, source) -> bool:
        """Whether a control message of source would be queued (a hint, read unlocked)."""
        lane = self._lanes.get(source)
        return lane is None or len(lane.fifo) < self.lane_size

    def _lane(self, source) -> _Lane:
        lane = self._lanes.get(source)
        if lane is None:
            if len(self._lanes) >= self.max_sources:
                lanes = self._lanes
                longest = max(lanes, key=lambda s: (len(lanes[s]), lanes[s].arrivals))
                self.dropped += len(self._lanes.pop(longest))
                self.evictions += 1
            lane = self._lanes[source] = _Lane()
        return lane

    def put(self, source, item) -> bool:
        """Queue a control message; False if its source's lane is full."""
        with self._lock:
            lane = self._lane(source)
            lane.arrivals += 1
            if len(lane.fifo) >= self.lane_size:
                return False
            lane.fifo.append(item)
            return True

    def put_latest(self, source, key, item) -> None:
        """Keep item as source's latest of its kind (key), replacing the one before."""
        with self._lock:
            lane = self._lane(source)
            lane.arrivals += 1
            lane.latest[key] = item

    def get(self):
        """The next item, round robin over the sources; None when all lanes are empty."""
        with self._lock:
            if not self._lanes:
                return None
            source, lane = self._lanes.popitem(last=False)
            if lane.fifo:
                item = lane.fifo.popleft()
            else:
                item = lane.latest.pop(next(iter(lane.latest)))
            if len(lane):
                self._lanes[source] = lane  # to the back of the round
            return item
