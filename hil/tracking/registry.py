"""Detectors by name, as a protocol file names them."""

from __future__ import annotations

from collections.abc import Callable

from hil.config import ConfigError
from hil.tracking.detection import Detector


def _das() -> Detector:
    from hil.tracking.das import DelayAndSumDetector

    return DelayAndSumDetector()


DETECTORS: dict[str, Callable[[], Detector]] = {
    "das": _das,
}


def make_detector(name: str) -> Detector:
    factory = DETECTORS.get(name)
    if factory is None:
        raise ConfigError(f"tracking.detector: unknown detector {name!r} (allowed: {', '.join(DETECTORS)})")
    return factory()
