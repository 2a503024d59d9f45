"""8-bit previews for viewers that show `sensor_msgs/Image` as it is (Foxglove), on their own topics.

Switched on by the protocol (`recording: {previews: true}`); the raw `16SC1` channel data stays
the recording of record. Both previews carry the frame's pulse stamp and `frame_id` `probe`:

- `/scanner/channel_preview`: the channel data as `mono8`, rows = samples, columns = channels,
  128 + 127 * sample / max |sample| of the frame (mid-grey is zero).
- `/tracking/beamformed`: the delay-and-sum envelope as `mono8`, log-compressed over
  `DYNAMIC_RANGE_DB` below the frame's peak; rows = depth (axial 10..120 mm), columns = lateral
  (-45..45 mm), both on a `DISPLAY_STEP_M` grid (the `hil.tracking.das.DasConfig` defaults).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from hil.recording.messages import PROBE_FRAME, header

DISPLAY_STEP_M = 1e-3          # the beamformed preview's grid; the detector's own grid is 0.5 mm
DYNAMIC_RANGE_DB = 30.0

Float = npt.NDArray[np.float64]


class BeamformedDisplay:
    """The DAS envelope of a frame, log-compressed to 8 bits, with its axes (m)."""

    def __init__(self, step_m: float = DISPLAY_STEP_M, dynamic_range_db: float = DYNAMIC_RANGE_DB) -> None:
        from hil.tracking.das import DasConfig, DelayAndSumDetector

        self.detector = DelayAndSumDetector(DasConfig(coarse_step_m=(step_m, step_m)))
        self.dynamic_range_db = dynamic_range_db

    def image(self, frame: ChannelFrame) -> tuple[npt.NDArray[np.uint8], Float, Float]:
        """The frame's preview; black for a header speed no delay can be computed from (NaN, 900 m/s).

        Why black: such a frame is recorded and not tracked (`Tracker.track`), and an image formed at
        that speed would show nothing true of the medium.
        """
        from hil.tracking.sound_speed import speed_in_range

        if not speed_in_range(frame.sound_speed_m_s):
            lateral, axial = self.detector.config.grid_m()
            return np.zeros((axial.size, lateral.size), dtype=np.uint8), lateral, axial
        das = self.detector.image(frame)
        img = das.image
        peak = float(img.max())
        if peak <= 0:
            return np.zeros(img.shape, dtype=np.uint8), das.lateral_m, das.axial_m
        db = 20.0 * np.log10(np.maximum(img / peak, 1e-6))
        scaled = np.clip((db + self.dynamic_range_db) * (255.0 / self.dynamic_range_db), 0, 255)
        return scaled.astype(np.uint8), das.lateral_m, das.axial_m


def channel_preview_u8(samples: npt.NDArray[np.int16]) -> npt.NDArray[np.uint8]:
    peak = float(np.abs(samples).max()) if samples.size else 0.0
    if peak <= 0:
        return np.full(samples.shape, 128, dtype=np.uint8)
    scaled = np.clip(128.0 + samples.astype(np.float32) * (127.0 / peak), 0, 255)
    out: npt.NDArray[np.uint8] = scaled.astype(np.uint8)
    return out


def mono8(t_ns: int, image: npt.NDArray[np.uint8]) -> dict[str, Any]:
    data = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = data.shape
    return {"header": header(t_ns, PROBE_FRAME), "height": height, "width": width, "encoding": "mono8",
            "is_bigendian": 0, "step": width, "data": data.tobytes()}


def preview_listener(recorder: Any, now_ns: Callable[[], int]) -> Callable[[Any], None]:
    """A `FrameListener` writing both previews of each frame to `recorder` (a `Recorder`)."""
    display = BeamformedDisplay()

    def listen(record: Any) -> None:
        t = int(record.pulse.t_ns)
        log_ns = now_ns()
        recorder.write("/scanner/channel_preview", mono8(t, channel_preview_u8(record.frame.samples)), log_ns)
        img, _, _ = display.image(record.frame)
        recorder.write("/tracking/beamformed", mono8(t, img), log_ns)

    return listen
