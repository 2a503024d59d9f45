"""The real rig's host clock."""

from __future__ import annotations

import time


class WallClock:
    """UNIX time in nanoseconds; every stamp of a real run is on this clock."""

    def now_ns(self) -> int:
        return time.time_ns()

    def wall_now_ns(self) -> int | None:
        return time.time_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        delay_s = (t_ns - time.time_ns()) / 1e9
        if delay_s > 0:
            time.sleep(delay_s)
