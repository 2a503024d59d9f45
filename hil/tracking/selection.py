"""Choosing the tool tip among several source detections (the study's amplitude-aware rule).

A low-amplitude proximal artifact can score well with a detector; weighing the signal amplitude
at each detection's peak in the choice is what keeps the tracker on the real tip. A peak outside
the recorded aperture has no measured amplitude (0), so it is ranked by its score alone rather
than being penalised for where it lies.
"""

from __future__ import annotations

from collections.abc import Sequence

from hil.config import SelectionSpec
from hil.tracking.detection import Detection


def selection_key(detection: Detection, spec: SelectionSpec) -> float:
    if detection.amplitude <= 0.0:
        return detection.score
    return spec.score_weight * detection.score + spec.amplitude_weight * detection.amplitude


def select_tip(detections: Sequence[Detection], spec: SelectionSpec) -> Detection | None:
    """The source detection with the largest key, or None when there is no source."""
    sources = [d for d in detections if d.label == "source"]
    if not sources:
        return None
    return max(sources, key=lambda d: selection_key(d, spec))
