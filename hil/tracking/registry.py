"""Detectors by name, as a protocol file names them; or a file by its path: a `torch.export` program
(`.pt2`, `exported.py`), or a weights file that `hil train` wrote (`.pt`, with its `.sha256` beside it).

A weights file given by path must have its `.sha256`: it is the file's identity in every recording
made with it, and a file without one (copied without it, or edited) is refused before anything moves.
"""

from __future__ import annotations

import dataclasses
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


WEIGHTS_SUFFIX = ".pt"


def is_weights_file(name: str) -> bool:
    """Whether a detector name is a path to a weights file of `hil train` rather than a registered name."""
    return name.lower().endswith(WEIGHTS_SUFFIX)


def is_detector_file(name: str) -> bool:
    """Whether a detector name is a path (a `.pt` weights file or a `.pt2` program)."""
    from hil.tracking.exported import is_exported

    return is_weights_file(name) or is_exported(name)


def _weights_file(path: Path, precision: str) -> Detector:
    from hil.tracking.learned.detector import LearnedDetector

    path = path.resolve()
    if not path.is_file():
        raise ConfigError(f"tracking.detector: {path}: weights file not found")
    sidecar = path.with_name(path.name + ".sha256")
    if not sidecar.is_file():
        raise ConfigError(f"tracking.detector: {path}: no {sidecar.name} beside it (hil train writes one; a "
                          "weights file is used only with its checksum)")
    try:
        return LearnedDetector(path, precision=precision, name=str(path))
    except ValueError as exc:
        raise ConfigError(f"tracking.detector: {exc}") from None


def make_detector(name: str, base_dir: Path | None = None, precision: str = "auto",
                  tip_lit_length_m: float = 0.0) -> Detector:
    """The registered detector `name`, or the file at path `name` (relative to `base_dir`): a weights
    file of `hil train` (`.pt`, its `.sha256` required) or an exported program (`.pt2`).

    `precision`: the learned networks' arithmetic (`auto`, `float32`, `bfloat16`); an exported
    program runs as it was exported, delay-and-sum has no network. `tip_lit_length_m`: how far up
    the tool the tip is lit (the rig's `tip_lit_length_mm`), which sets how the speed fit reads
    each waveform (`sound_speed.for_tip`).
    """
    detector = _make(name, base_dir, precision)
    set_tip_lit_length(detector, tip_lit_length_m)
    from hil.tracking.sound_speed import compile_loops

    compile_loops()        # every detector places and fits with them: compiled now, not on the first frame
    return detector


def _make(name: str, base_dir: Path | None, precision: str) -> Detector:
    from hil.tracking.exported import EXPORTED_SUFFIX, ExportedDetector, is_exported

    if is_weights_file(name):
        path = Path(name).expanduser()
        return _weights_file(path if path.is_absolute() or base_dir is None else base_dir / path, precision)
    if is_exported(name):
        path = Path(name).expanduser()
        try:
            return ExportedDetector(path if path.is_absolute() or base_dir is None else base_dir / path)
        except ValueError as exc:
            raise ConfigError(f"tracking.detector: {exc}") from None
    factory = DETECTORS.get(name)
    if factory is None:
        raise ConfigError(f"tracking.detector: unknown detector {name!r} (allowed: {', '.join(DETECTORS)}, "
                          f"a weights file of hil train, a {WEIGHTS_SUFFIX} file, or a torch.export program, a "
                          f"{EXPORTED_SUFFIX} file)")
    return factory(precision)


def set_tip_lit_length(detector: Detector, tip_lit_length_m: float) -> None:
    """Set the speed fit of `detector` (and of the one a rule wraps) for a tip lit along `tip_lit_length_m`."""
    from hil.tracking.das import DelayAndSumDetector
    from hil.tracking.exported import ExportedDetector
    from hil.tracking.learned.detector import LearnedDetector, ProximalRule
    from hil.tracking.sound_speed import for_tip

    if isinstance(detector, ProximalRule):
        set_tip_lit_length(detector.inner, tip_lit_length_m)
    elif isinstance(detector, LearnedDetector):
        config = detector.detector_config
        detector.detector_config = dataclasses.replace(config, speed_fit=for_tip(config.speed_fit, tip_lit_length_m))
    elif isinstance(detector, DelayAndSumDetector | ExportedDetector):
        detector.speed_fit = for_tip(detector.speed_fit, tip_lit_length_m)
