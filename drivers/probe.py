"""The ultrasound probe: the Verasonics P4-2v phased array, described once.

Why here, in the bottom layer: the simulator renders frames for this probe and the tracking
beamforms them, and neither may import the other; both read the probe from this module.

Element positions follow the scanner's wire format (`ChannelFrame`): element i of n sits at
lateral (i - (n - 1) / 2) x pitch, depth 0, the array centred on the probe's axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import overload

import numpy as np
import numpy.typing as npt

__all__ = ["P4_2V", "ProbeSpec", "element_index", "element_lateral_m", "lateral_of_element_m",
           "outer_element_lateral_m"]


@dataclass(frozen=True)
class ProbeSpec:
    """A linear or phased array and the sampling the scanner runs it with."""

    n_elements: int
    pitch_m: float
    element_width_m: float
    centre_frequency_hz: float
    fractional_bandwidth: float     # -6 dB, of the centre frequency
    fs_hz: float                    # the scanner's sampling rate for this probe (4 x 2.97 MHz)


P4_2V = ProbeSpec(n_elements=64, pitch_m=0.3e-3, element_width_m=0.25e-3, centre_frequency_hz=2.7e6,
                  fractional_bandwidth=0.74, fs_hz=11.88e6)


def element_lateral_m(n_elements: int, pitch_m: float) -> npt.NDArray[np.float64]:
    """Lateral positions (m) of the elements, in order, centred on 0."""
    lateral: npt.NDArray[np.float64] = (np.arange(n_elements, dtype=np.float64) - (n_elements - 1) / 2) * pitch_m
    return lateral


def outer_element_lateral_m(n_elements: int, pitch_m: float) -> float:
    """How far (m) the outermost element's centre lies from the array's centre."""
    return (n_elements - 1) / 2 * pitch_m


def lateral_of_element_m(index: float, n_elements: int, pitch_m: float) -> float:
    """Lateral position (m) of element `index` (fractional indices lie between elements)."""
    return (index - (n_elements - 1) / 2) * pitch_m


@overload
def element_index(lateral_m: float, n_elements: int, pitch_m: float) -> float: ...
@overload
def element_index(lateral_m: npt.NDArray[np.float64], n_elements: int,
                  pitch_m: float) -> npt.NDArray[np.float64]: ...
def element_index(lateral_m: float | npt.NDArray[np.float64], n_elements: int,
                  pitch_m: float) -> float | npt.NDArray[np.float64]:
    """The (fractional) element index at a lateral position: the inverse of `element_lateral_m`."""
    return lateral_m / pitch_m + (n_elements - 1) / 2
