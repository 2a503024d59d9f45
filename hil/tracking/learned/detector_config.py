"""`DetectorConfig`: every tuned setting of the learned detector's placement, head and speed fit, in one place.

Why one frozen, versioned config saved with the weights: the waveform head is fitted to the
features the placement computes, so a change to any setting here (a search radius, a feature's
scaling) silently changes what the shipped head reads. The weights file carries the config the
head was fitted under (`detector_config`: version, digest, settings), and the detector refuses a
file whose config is not this code's (`check_saved`), naming both digests. Changing a setting
means bumping `VERSION` or refitting the head (`python -m hil.tracking.learned.train --head-only`).
The speed fit and the later looks act after the head, and the head's fit never reads them: a
change to those alone (`AFTER_HEAD`) is written into a file by `rewrite_after_head`
(`train --after-head-only`), which refuses a file whose other settings are not this code's.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivers.probe import P4_2V
from hil.tracking.coherent import MATCHED_FRACTIONAL_BANDWIDTH, ApexSearch
from hil.tracking.sound_speed import SPEED_FIT, SpeedFitSettings

__all__ = [
    "CONFIG_KEY",
    "DETECTOR_CONFIG",
    "DetectorConfig",
    "FeatureSettings",
    "HeadFitSettings",
    "PlacementSettings",
    "SecondLookSettings",
    "check_saved",
    "rewrite_after_head",
]

VERSION = 4      # 2: the speed fit's leading reading; 3: the second look; 4: its look at the measured speed
CONFIG_KEY = "detector_config"      # the weights file's key
AFTER_HEAD = ("speed_fit", "second_look")   # the sections the head's fit never reads

FEATURE_NAMES = (
    "source_evidence", "artifact_evidence", "coherence", "relative_strength", "log_relative_strength",
    "depth_behind_strongest", "outside_aperture", "axial", "peaks_merged", "other_waveforms",
    "strongest_other", "reflection_gain", "reflection_shift", "apex_source_evidence",
    "apex_artifact_evidence", "companion", "ahead_of_other", "behind_other", "beyond_edge_angle",
    "from_edge")


@dataclass(frozen=True)
class PlacementSettings:
    """How network peaks become waveforms (`waveforms.locate_waveforms`)."""

    element_width_m: float = P4_2V.element_width_m        # the directivity the implied strength divides out
    centre_frequency_hz: float = P4_2V.centre_frequency_hz
    fractional_bandwidth: float = MATCHED_FRACTIONAL_BANDWIDTH   # the matched band placement beamforms in
    covered_m: float = 1.5e-3          # a later peak this near a waveform's apex leads back to it
    same_waveform_m: float = 2e-3      # apexes this near are one waveform
    walk_m: float = 2.5e-3             # a peak's patch that ends farther than this from the peak has walked
    own_focused: float = 0.7           # ... and what focuses at the peak's place once the walked-to waveform is out
    own_edge_m: float = 3e-3           # peaks up to this far beyond the array's edge get the second look too
    lone_reach_m: float = 15e-3        # a source this near an artifact-called waveform: it is not alone
    companion_lateral_m: float = 7e-3  # the search box about the waveform: ±7 mm lateral,
    companion_axial_m: tuple[float, float] = (-8e-3, 0.5e-3)   # 8 mm shallower to 0.5 mm deeper
    companion_step_m: float = 0.5e-3
    companion_min_axial_m: float = 2e-3   # no box rows shallower than this
    companion_element_step: int = 2       # the box's image sums every 2nd element
    companion_relative: float = 0.3    # a companion's image peak against the waveform's (the residue is fainter)
    companion_strength: float = 0.5    # ... and its implied strength: a source is not much fainter than its
    #                                    reflection (Table I: 0.7-1.1 against at most 1.05); faint clutter is not one
    lead_reach_m: float = 15e-3        # other waveforms this near are asked whether one leads the other
    lead_slack_m: float = 0.5e-3       # ... up to this much behind on some element (the fitted curves are not exact)
    lead_strength_ratio: float = 0.4   # ... when the two are within this factor of each other's strength


@dataclass(frozen=True)
class FeatureSettings:
    """The head's inputs (`waveforms.waveform_features`): their names, in order, and their scalings."""

    names: tuple[str, ...] = FEATURE_NAMES
    log_strength_floor: float = 1e-3
    depth_scale_m: float = 10e-3       # depth behind the strongest, in this unit ...
    depth_clip: float = 2.0            # ... clipped to ±this
    axial_scale_m: float = 0.1
    peaks_cap: int = 6                 # merged peaks, counted up to this, over it
    others_cap: int = 3                # other focused waveforms, likewise
    reflection_shift_scale_m: float = 15e-3
    edge_angle_max: float = 3.0        # beyond the edge over the depth, clipped to [0, this]
    edge_scale_m: float = 10e-3        # signed distance from the edge, in this unit ...
    edge_range: tuple[float, float] = (-1.0, 3.0)   # ... clipped to this


@dataclass(frozen=True)
class HeadFitSettings:
    """The hard stratum of the head's data (`head_fit.hard_pair`)."""

    hard_amplitude: float = 0.77       # a reflection this bright (Table I's bright 5 %) ...
    hard_within_m: float = 8e-3        # ... whose apex lies this near its source


@dataclass(frozen=True)
class SecondLookSettings:
    """A frame in which the head calls no waveform a source is decoded again, at a lower network threshold.

    Why: a source far beyond the array's edge, at a steep angle, reaches the elements faintly and
    its network peak can stay under the detector's threshold, while the placement and the head,
    handed that peak, place and label it as surely as any. Why only there: a lower threshold in
    every frame lets weak peaks (lobes, reflections' flanks) into every frame's placement, which
    costs more sources than it finds.

    A frame that still has no source is looked at once more, with the speed the strongest waveform's
    arrival times give (`sound_speed.fit_speed`) in place of the header's: the network's peaks are
    decoded, placed and labelled at that speed. Why: a shallow source far beyond the edge reaches
    the array at a steep angle, where a header 40-100 m/s off the medium places its apex millimetres
    away, in a patch that focuses poorly (coherence 0.6-0.7), and the head calls it nothing; the fit,
    which reads the times and not the focus, places it, and at the speed it measured the waveform
    focuses (coherence 1.0) and the head labels it a source. Where that speed is within
    `measured_speed_min_difference_m_s` of the header's, the look would see what the first saw.

    The head's fit never reads this section: it is fitted on the first look's peaks (`head_fit`).
    """

    threshold: float = 0.1             # the network's peak probability, against the detector's own threshold
    # a frame still without a source is looked at once more with the speed its strongest waveform's
    # arrival times give, where that differs from the header's by more than this (the docstring says why)
    measured_speed_min_difference_m_s: float = 10.0


@dataclass(frozen=True)
class DetectorConfig:
    version: int = VERSION
    search: ApexSearch = field(default_factory=ApexSearch)
    placement: PlacementSettings = field(default_factory=PlacementSettings)
    features: FeatureSettings = field(default_factory=FeatureSettings)
    speed_fit: SpeedFitSettings = SPEED_FIT
    head_fit: HeadFitSettings = field(default_factory=HeadFitSettings)
    second_look: SecondLookSettings = field(default_factory=SecondLookSettings)

    def settings(self) -> dict[str, Any]:
        """Every field as plain JSON values (tuples as lists): what the weights file stores."""
        out: dict[str, Any] = json.loads(json.dumps(asdict(self)))
        return out

    def digest(self) -> str:
        return settings_digest(self.settings())

    def saved(self) -> dict[str, Any]:
        """The weights file's `detector_config` entry."""
        return {"version": self.version, "digest": self.digest(), "settings": self.settings()}


def settings_digest(settings: Any) -> str:
    """sha256 of the settings' canonical JSON (sorted keys, floats as Python writes them)."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


DETECTOR_CONFIG = DetectorConfig()


def check_saved(path: Path, saved: object, expected: DetectorConfig = DETECTOR_CONFIG) -> None:
    """Raise ValueError unless a weights file's `detector_config` is `expected`'s.

    The found digest is computed from the saved settings themselves, not read from the file, so
    an edited setting is caught even where the stored digest was left as it was.
    """
    want = expected.digest()
    if not isinstance(saved, dict) or not isinstance(saved.get("settings"), dict):
        raise ValueError(f"{path}: no {CONFIG_KEY} (expected version {expected.version}, digest {want}): "
                         "the waveform head was fitted under unknown settings; refit it "
                         "(python -m hil.tracking.learned.train --head-only --out <file>)")
    version = saved.get("version")
    try:
        found = settings_digest(saved["settings"])
    except (TypeError, ValueError):
        found = "unreadable"
    if version != expected.version or found != want:
        differing = _differing_sections(saved["settings"], expected)
        if differing and set(differing) <= set(AFTER_HEAD):
            # only what acts after the head differs: its fit stands, the file needs this code's settings
            raise ValueError(f"{path}: {CONFIG_KEY} version {version}, digest {found} is not this code's "
                             f"version {expected.version}, digest {want}: its {', '.join(differing)} settings "
                             "differ, which the head never reads; write this code's into the file "
                             "(python -m hil.tracking.learned.train --after-head-only --out <file>)")
        raise ValueError(f"{path}: {CONFIG_KEY} version {version}, digest {found} is not this code's "
                         f"version {expected.version}, digest {want}: the waveform head was fitted under other "
                         "placement or feature settings; refit it "
                         "(python -m hil.tracking.learned.train --head-only --out <file>)")


def _differing_sections(saved_settings: dict[str, Any], expected: DetectorConfig) -> list[str]:
    """The config sections (besides `version`) in which a saved config differs from `expected`'s."""
    want = expected.settings()
    return sorted(k for k in set(want) | set(saved_settings)
                  if k != "version" and saved_settings.get(k) != want.get(k))


def rewrite_after_head(path: Path, payload: dict[str, Any], expected: DetectorConfig = DETECTOR_CONFIG) -> None:
    """Put `expected`'s config into a weights file's payload (in place) where only `AFTER_HEAD` sections differ.

    Why this is not a refit in disguise: the head is fitted on the network's first-look peaks, the
    placement and the features (`head_fit.fit_head`), none of which reads the speed fit or the
    second look, so a refit under the new settings would give the same head. Any other section
    that differs raises ValueError, naming it: there the head must be refitted.
    """
    saved = payload.get(CONFIG_KEY)
    if not isinstance(saved, dict) or not isinstance(saved.get("settings"), dict):
        raise ValueError(f"{path}: no {CONFIG_KEY}: refit its head (python -m hil.tracking.learned.train "
                         "--head-only --out <file>)")
    differing = [k for k in _differing_sections(saved["settings"], expected) if k not in AFTER_HEAD]
    if differing:
        raise ValueError(f"{path}: its {', '.join(differing)} settings are not this code's; the head reads them: "
                         "refit it (python -m hil.tracking.learned.train --head-only --out <file>)")
    payload[CONFIG_KEY] = expected.saved()
