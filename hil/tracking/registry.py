"""Detectors by name, as a protocol file names them; or a `torch.export` program by its path (`exported.py`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hil.config import ConfigError
from hil.tracking.detection import Detector


def _das(precision: str = "auto") -> Detector:
    from hil.tracking.das import DelayAndSumDetector

    return DelayAndSumDetector()


def _learned(variant: str) -> Callable[[str], Detector]:
    def make(precision: str = "auto") -> Detector:
        from hil.tracking.learned.detector import LearnedDetector, default_weights

        try:
            return LearnedDetector(default_weights(variant), precision=precision)
        except ValueError as exc:
            raise ConfigError(f"tracking.detector: {variant}: {exc}") from None

    return make


def _proximal(precision: str = "auto") -> Detector:
    """The earlier "most proximal waveform" rule on delay-and-sum peaks."""
    from hil.tracking.das import DelayAndSumDetector
    from hil.tracking.learned.detector import ProximalRule

    return ProximalRule(DelayAndSumDetector(), "proximal")


def _point_source_proximal(precision: str = "auto") -> Detector:
    """The study's comparison model: the point-source network with the most-proximal rule."""
    from hil.tracking.learned.detector import ProximalRule

    return ProximalRule(_learned("point_source")(precision), "point_source_proximal")


# each factory takes the learned networks' precision (`TrackingSpec.precision`); the others ignore it
DETECTORS: dict[str, Callable[[str], Detector]] = {
    "das": _das,
    "amplitude_aware": _learned("amplitude_aware"),
    "point_source": _learned("point_source"),
    "proximal": _proximal,
    "point_source_proximal": _point_source_proximal,
}


def make_detector(name: str, base_dir: Path | None = None, precision: str = "auto") -> Detector:
    """The registered detector `name`, or the exported program at path `name` (relative to `base_dir`).

    `precision`: the learned networks' arithmetic (`auto`, `float32`, `bfloat16`); an exported
    program runs as it was exported, delay-and-sum has no network.
    """
    from hil.tracking.exported import EXPORTED_SUFFIX, ExportedDetector, is_exported

    if is_exported(name):
        path = Path(name).expanduser()
        try:
            return ExportedDetector(path if path.is_absolute() or base_dir is None else base_dir / path)
        except ValueError as exc:
            raise ConfigError(f"tracking.detector: {exc}") from None
    factory = DETECTORS.get(name)
    if factory is None:
        raise ConfigError(f"tracking.detector: unknown detector {name!r} (allowed: {', '.join(DETECTORS)}, "
                          f"or a torch.export program, a {EXPORTED_SUFFIX} file)")
    return factory(precision)
