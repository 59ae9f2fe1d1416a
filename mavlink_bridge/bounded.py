"""Containers whose size does not depend on what the network sends."""

from __future__ import annotations

import time
from collections import OrderedDict


class LruDict(OrderedDict):
    """A dict of at most ``maxlen`` entries: setting a new key beyond that evicts the
    least recently set or touched one (``touch``)."""

    def __init__(self, maxlen: int):
        super().__init__()
        self.maxlen = maxlen
        self.evicted = 0

    def __setitem__(self, key, value) -> None:
        if key in self:
            self.move_to_end(key)
        super().__setitem__(key, value)
        while len(self) > self.maxlen:
            self.popitem(last=False)
            self.evicted += 1

    def touch(self, key) -> None:
        self.move_to_end(key)


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` saved: ``take(n)`` is False (and
    takes nothing) when fewer than n are left."""

    def __init__(self, rate: float, burst: float, clock=time.monotonic):
        self.rate, self.burst, self._clock = rate, burst, clock
        self.tokens = burst
        self._t = clock()

    def take(self, n: float = 1.0) -> bool:
        now = self._clock()
        self.tokens = min(self.burst, self.tokens + (now - self._t) * self.rate)
        self._t = now
        if self.tokens < n:
            return False
        self.tokens -= n
        return True
