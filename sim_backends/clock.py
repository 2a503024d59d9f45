"""The simulation's virtual clock: a small discrete-event scheduler.

Determinism comes from one rule: only the thread that sleeps on the clock moves it, and it runs
every timer that falls due on the way, in time order, in its own thread. The simulated devices
react to those timers (the laser's flash lamp ticks, the scanner's acquisitions) and to commands;
they never advance time themselves. So the world at any virtual instant depends only on what was
commanded before it, not on how threads and sockets happened to interleave.

In real-time mode the same schedule is paced to the wall clock; the events and their stamps are
identical, only slower.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

# A fixed epoch, so that stamps are the same from run to run (2026-01-01T00:00:00Z).
SIM_EPOCH_NS = 1_767_225_600 * 1_000_000_000


@dataclass(order=True)
class _Timer:
    t_ns: int
    seq: int
    fn: Callable[[int], None] = field(compare=False)
    period_ns: int = field(default=0, compare=False)
    cancelled: bool = field(default=False, compare=False)

    def cancel(self) -> None:
        self.cancelled = True


class SimClock:
    """Virtual time in nanoseconds, advanced by `sleep_until_ns`, optionally paced to wall time."""

    def __init__(self, realtime: bool = False, start_ns: int = SIM_EPOCH_NS) -> None:
        self.realtime = realtime
        self._now_ns = start_ns
        self._start_ns = start_ns
        self._wall_anchor_ns = time.monotonic_ns()
        self._timers: list[_Timer] = []
        self._seq = itertools.count()
        self._lock = threading.RLock()
        self._settle_hooks: list[Callable[[], None]] = []

    def add_settle_hook(self, fn: Callable[[], None]) -> None:
        """Run `fn` before each timer fires: where a simulated link must finish what it started
        in wall time (a client reconnecting) before virtual time moves on."""
        self._settle_hooks.append(fn)

    def now_ns(self) -> int:
        return self._now_ns

    def wall_now_ns(self) -> int | None:
        """Where the wall clock is on the virtual timeline (real time only): for latency figures."""
        if not self.realtime:
            return None
        return self._start_ns + (time.monotonic_ns() - self._wall_anchor_ns)

    def call_at(self, t_ns: int, fn: Callable[[int], None]) -> _Timer:
        """Run `fn(t_ns)` when the clock reaches `t_ns` (in the thread that advances it)."""
        timer = _Timer(t_ns, next(self._seq), fn)
        with self._lock:
            heapq.heappush(self._timers, timer)
        return timer

    def call_every(self, period_ns: int, fn: Callable[[int], None], first_ns: int) -> _Timer:
        """Run `fn(t)` at `first_ns`, `first_ns + period_ns`, ... until cancelled."""
        if period_ns <= 0:
            raise ValueError("period_ns must be positive")
        timer = _Timer(first_ns, next(self._seq), fn, period_ns)
        with self._lock:
            heapq.heappush(self._timers, timer)
        return timer

    def sleep_until_ns(self, t_ns: int) -> None:
        with self._lock:
            while self._timers and self._timers[0].t_ns <= t_ns:
                timer = heapq.heappop(self._timers)
                if timer.cancelled:
                    continue
                for hook in self._settle_hooks:
                    hook()
                self._advance(max(timer.t_ns, self._now_ns))
                timer.fn(timer.t_ns)
                if timer.period_ns and not timer.cancelled:
                    timer.t_ns += timer.period_ns
                    timer.seq = next(self._seq)
                    heapq.heappush(self._timers, timer)
            if t_ns > self._now_ns:
                self._advance(t_ns)

    def sleep_s(self, duration_s: float) -> None:
        self.sleep_until_ns(self._now_ns + int(round(duration_s * 1e9)))

    def _advance(self, t_ns: int) -> None:
        if self.realtime:
            wall_target = self._wall_anchor_ns + (t_ns - self._start_ns)
            delay_s = (wall_target - time.monotonic_ns()) / 1e9
            if delay_s > 0:
                time.sleep(delay_s)
        self._now_ns = t_ns
