"""The one module that talks to Rerun: a run's recording as an `.rrd`, and live streaming.

Two ways in:

- `write_rrd(mcap_path, rrd_path)`: after a run, convert its MCAP (the recording of record) into
  a Rerun recording with a default blueprint. Everything is sent in columns (`send_columns`),
  the 500 Hz robot poses included, so the conversion costs well under a second plus the
  beamforming of the display images.
- `live_listener(...)`: a `FrameListener` for `Acquisition.listeners` that streams each frame
  to a viewer while the run goes on (`hil run --viewer`)::

      from hil.rerun_log import live_listener
      listener = live_listener(probe_in_base, spawn=True)      # or url="rerun+http://host:9876/proxy"
      runner.acq.listeners.append(listener)
      ...                                                       # run
      listener.close()                                          # flush the stream

  The live stream shows what a frame carries (channel data and detections, the beamformed image,
  the tracked tip, score, amplitude, validity and, in simulation, the true tip). The robot's 500 Hz
  poses and the per-frame error against them are in the `.rrd` written after the run: poses do
  not pass through the frame listeners.

Entities (all on the `pulse_time` timeline, timestamps of the pulse or of the robot sample):
  channel_data/image, channel_data/detections   raw channel data, every detection boxed
  beamformed/image, beamformed/tracked, beamformed/robot, beamformed/truth   DAS image, mm
      (after a run at most RUN_MAX_BEAMFORMED frames get an image, evenly spaced, to keep the
      conversion under 20 % of a fast run; `write_rrd` alone, as `hil view` uses it, does all)
  world/base, world/probe (calibrated, /tf_static), world/robot_tip, world/robot_path,
  world/tracked_tip, world/tracked_path                                       3-D scene, metres
  series/lateral/{tracked,robot,truth}, series/axial/{...}, series/error/{lateral,axial},
  series/score, series/amplitude, series/valid                                time series, mm
  events                                                                      /events text log
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from drivers.geometry import RigidTransform
from drivers.interfaces import ChannelFrame
from drivers.probe import element_index, lateral_of_element_m
from hil.recording.previews import BeamformedDisplay
from hil.recording.reader import Recording, frame_of, read_recording

TIMELINE = "pulse_time"
APPLICATION_ID = "hil"
RUN_MAX_BEAMFORMED = 300       # beamformed display images written after a run (600 frames: every 2nd)
CHANNEL_X_SCALE = 4.0          # channel data is 1024 samples x 64 channels: widen it for display

Float = npt.NDArray[np.float64]

_COLORS = {
    "tracked": (40, 200, 90), "robot": (80, 140, 255), "truth": (250, 200, 40), "lateral": (240, 120, 60),
    "axial": (170, 90, 230), "score": (40, 200, 90), "amplitude": (80, 200, 220), "valid": (200, 200, 200),
    "source": (40, 230, 90), "artifact": (250, 80, 60), "invalid": (250, 150, 40),
}
_LEVEL = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}


# ---------------------------------------------------------------------------------------------
# Blueprint and the static scene
# ---------------------------------------------------------------------------------------------


def _eye(probe_in_base: RigidTransform | None) -> rrb.EyeControls3D | None:
    """Look at the image plane 40 mm in front of the probe, from the side and above."""
    if probe_in_base is None:
        return None
    target = probe_in_base.apply(np.array([[0.0, 0.0, 0.04]]))[0]
    position = target + np.array([0.10, -0.22, 0.12])
    return rrb.EyeControls3D(position=position.tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, 1.0])


def blueprint(probe_in_base: RigidTransform | None = None) -> rrb.Blueprint:
    """The default layout: images left, 3-D scene and events centre, time series right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="/channel_data", name="channel data + detections"),
                rrb.Spatial2DView(origin="/beamformed", name="beamformed (mm): tracked, robot"),
                column_shares=[1, 2],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="base, probe, tip paths", eye_controls=_eye(probe_in_base)),
                rrb.TextLogView(origin="/events", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/series/lateral", name="lateral (mm, probe)"),
                rrb.TimeSeriesView(origin="/series/axial", name="axial (mm, probe)"),
                rrb.TimeSeriesView(origin="/series/error", name="error (mm, mean removed)"),
                rrb.TimeSeriesView(origin="/series", contents=["/series/score", "/series/amplitude",
                                                                "/series/valid"],
                                   name="score, amplitude, validity"),
            ),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def _log_static(rec: rr.RecordingStream, probe_in_base: RigidTransform | None) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    axes = rr.Arrows3D(vectors=np.eye(3) * 0.05, colors=[(230, 60, 60), (60, 200, 60), (60, 100, 240)])
    rec.log("world/base", axes, static=True)
    if probe_in_base is not None:
        qx, qy, qz, qw = (float(v) for v in probe_in_base.quaternion_xyzw())
        rec.log("world/probe", rr.Transform3D(translation=probe_in_base.translation_m.tolist(),
                                              quaternion=rr.Quaternion(xyzw=[qx, qy, qz, qw])), static=True)
        rec.log("world/probe/axes", rr.Arrows3D(vectors=np.eye(3) * 0.02,
                                                colors=[(230, 60, 60), (60, 200, 60), (60, 100, 240)]),
                static=True)
        rec.log("world/probe/face", rr.Boxes3D(centers=[(0.0, 0.0, -0.004)], half_sizes=[(0.0096, 0.007, 0.004)],
                                               colors=[(200, 200, 200)], labels=["probe"]), static=True)
        x0, x1, z0, z1 = -0.045, 0.045, 0.01, 0.12
        field_strip = [(x0, 0, z0), (x1, 0, z0), (x1, 0, z1), (x0, 0, z1), (x0, 0, z0)]
        rec.log("world/probe/image_plane", rr.LineStrips3D([field_strip], colors=[(120, 120, 120)], radii=[0.0003]),
                static=True)
    styles = {
        "series/lateral/tracked": "tracked", "series/lateral/robot": "robot", "series/lateral/truth": "truth",
        "series/axial/tracked": "tracked", "series/axial/robot": "robot", "series/axial/truth": "truth",
        "series/error/lateral": "lateral", "series/error/axial": "axial", "series/score": "score",
        "series/amplitude": "amplitude", "series/valid": "valid",
    }
    for path, kind in styles.items():
        rec.log(path, rr.SeriesLines(colors=[_COLORS[kind]], names=[path.rsplit("/", 1)[-1]], widths=[1.5]),
                static=True)
    widen = rr.Transform3D(scale=[CHANNEL_X_SCALE, 1.0, 1.0])   # on each entity: the view's origin has none
    rec.log("channel_data/image", widen, static=True)
    rec.log("channel_data/detections", widen, static=True)


# ---------------------------------------------------------------------------------------------
# Geometry shared by the file and the live stream
# ---------------------------------------------------------------------------------------------


def _channel_pixel(lateral_m: float, axial_m: float, info: Any) -> tuple[float, float]:
    """Where a point in `probe` appears in the channel data: its nearest element, its arrival there."""
    col = element_index(lateral_m, info.n_channels, info.element_pitch_m) + 0.5
    col = min(max(col, 0.0), float(info.n_channels))
    dx = lateral_m - lateral_of_element_m(np.clip(round(col - 0.5), 0, info.n_channels - 1), info.n_channels,
                                          info.element_pitch_m)
    row = (float(np.hypot(dx, axial_m)) / info.sound_speed_m_s - info.t0_s) * info.fs_hz + 0.5
    return col, row


def _box_half_size(info: Any) -> tuple[float, float]:
    """About 3 elements by a 2 mm arrival window."""
    return 1.5, 1.0e-3 / info.sound_speed_m_s * info.fs_hz * 1.5


def _det_label(d: Any) -> str:
    return f"{d.label} {float(d.score):.2f}"


def _placement(lateral_m: Float, axial_m: Float) -> rr.Transform3D:
    """Pixels of the beamformed image onto millimetres of the image plane (pixel centres on the grid)."""
    dx = float(lateral_m[1] - lateral_m[0]) * 1e3 if lateral_m.size > 1 else 1.0
    dz = float(axial_m[1] - axial_m[0]) * 1e3 if axial_m.size > 1 else 1.0
    return rr.Transform3D(translation=[float(lateral_m[0]) * 1e3 - dx / 2, float(axial_m[0]) * 1e3 - dz / 2, 0.0],
                          scale=[dx, dz, 1.0])


def _times(t_ns: npt.ArrayLike) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, timestamp=np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]"))


def _scalars(rec: rr.RecordingStream, path: str, t_ns: npt.ArrayLike, values: npt.ArrayLike) -> None:
    values = np.asarray(values, dtype=np.float64)
    if values.size:
        rec.send_columns(path, indexes=[_times(t_ns)], columns=rr.Scalars.columns(scalars=values))


# ---------------------------------------------------------------------------------------------
# MCAP -> .rrd
# ---------------------------------------------------------------------------------------------


def write_rrd(mcap_path: Path, rrd_path: Path | None = None, *, beamform: bool = True,
              max_beamformed: int | None = None) -> Path:
    """Convert a recording into `recording.rrd` (beside it unless told) with the default blueprint.

    The beamformed display image is the conversion's main cost (about 2-4 ms a frame):
    `max_beamformed` caps how many frames get one (every n-th frame, evenly); None: every frame.
    """
    mcap_path = Path(mcap_path)
    rrd_path = Path(rrd_path) if rrd_path is not None else mcap_path.with_suffix(".rrd")
    data = read_recording(mcap_path, channel_data=True, detections=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=_recording_id(mcap_path), send_properties=False)
    rec.save(rrd_path, default_blueprint=blueprint(data.probe_in_base))
    try:
        rec.send_recording_name(mcap_path.parent.name or mcap_path.stem)
        _log_static(rec, data.probe_in_base)
        n = len(data.channel_data.t_ns) if data.channel_data is not None else 0
        stride = max(1, math.ceil(n / max_beamformed)) if max_beamformed and n else 1
        _send_frames(rec, data, beamform=beamform, stride=stride)
        _send_tracking(rec, data)
        _send_robot(rec, data)
        _send_events(rec, data)
        rec.flush()
    finally:
        rec.disconnect()
    return rrd_path


def write_rrd_beside(mcap_path: Path, max_beamformed: int | None = RUN_MAX_BEAMFORMED) -> dict[str, Any]:
    """For `execute_run`: write OUT/recording.rrd; what to add to the report (never raises).

    After a run the beamformed images are capped (`RUN_MAX_BEAMFORMED`, the run's budget: under
    20 % of its wall time); `hil view` on a run without an .rrd converts every frame.
    """
    t0 = time.perf_counter()
    try:
        path = write_rrd(mcap_path, max_beamformed=max_beamformed)
    except Exception as exc:  # a display file must never fail a run that recorded its data
        return {"rerun_recording": None, "rerun_error": f"{type(exc).__name__}: {exc}"}
    return {"rerun_recording": str(path), "rerun_write_s": round(time.perf_counter() - t0, 3)}


def _recording_id(mcap_path: Path) -> str:
    import hashlib

    return hashlib.sha256(str(mcap_path.resolve()).encode()).hexdigest()[:32]


def _send_frames(rec: rr.RecordingStream, data: Recording, beamform: bool, stride: int) -> None:
    frames = data.channel_data
    if frames is None or not frames.t_ns:
        return
    height, width = frames.shape
    rec.log("channel_data/image", rr.Image.from_fields(
        format=rr.components.ImageFormat(width=width, height=height, color_model=rr.ColorModel.L,
                                         channel_datatype=rr.ChannelDatatype.I16)), static=True)
    rec.send_columns("channel_data/image", indexes=[_times(frames.t_ns)],
                     columns=rr.Image.columns(buffer=[np.frombuffer(b, dtype=np.uint8) for b in frames.data]))
    # every detection boxed, in the channel data's pixels
    centers, halves, labels, colors, lengths = [], [], [], [], []
    for t in frames.t_ns:
        info, dets = data.frame_info.get(t), data.detections.get(t, [])
        lengths.append(len(dets) if info is not None else 0)
        if info is None:
            continue
        for d in dets:
            centers.append(_channel_pixel(float(d.lateral_m), float(d.axial_m), info))
            halves.append(_box_half_size(info))
            labels.append(_det_label(d))
            colors.append(_COLORS.get(str(d.label), _COLORS["source"]))
    cols = rr.Boxes2D.columns(centers=np.asarray(centers, dtype=np.float32).reshape(-1, 2),
                              half_sizes=np.asarray(halves, dtype=np.float32).reshape(-1, 2),
                              labels=labels, colors=np.asarray(colors, dtype=np.uint8).reshape(-1, 3))
    rec.send_columns("channel_data/detections", indexes=[_times(frames.t_ns)], columns=cols.partition(lengths))
    if not beamform:
        return
    bf = BeamformedDisplay()
    images, t_img = [], []
    lat: Float | None = None
    ax: Float | None = None
    for k in range(0, len(frames.t_ns), stride):
        t = frames.t_ns[k]
        info = data.frame_info.get(t)
        if info is None:
            continue
        samples = np.frombuffer(frames.data[k], dtype="<i2").reshape(height, width)
        img, lat, ax = bf.image(frame_of(samples, info))
        images.append(img.reshape(-1))
        t_img.append(t)
    if not images or lat is None or ax is None:
        return
    rec.log("beamformed/image", _placement(lat, ax), static=True)
    rec.log("beamformed/image", rr.Image.from_fields(
        format=rr.components.ImageFormat(width=lat.size, height=ax.size, color_model=rr.ColorModel.L,
                                         channel_datatype=rr.ChannelDatatype.U8),
        magnification_filter=rr.components.MagnificationFilter.Linear), static=True)
    rec.send_columns("beamformed/image", indexes=[_times(t_img)], columns=rr.Image.columns(buffer=images))


def _send_tracking(rec: rr.RecordingStream, data: Recording) -> None:
    tip = data.tips
    t = tip.t_ns
    if not len(t):
        return
    det, valid = tip.detected, tip.valid
    lat_mm, ax_mm = tip.lateral_m * 1e3, tip.axial_m * 1e3
    _scalars(rec, "series/lateral/tracked", t[valid], lat_mm[valid])     # the tracked position: valid frames
    _scalars(rec, "series/axial/tracked", t[valid], ax_mm[valid])
    _scalars(rec, "series/score", t, tip.score)
    _scalars(rec, "series/amplitude", t, tip.amplitude)
    _scalars(rec, "series/valid", t, valid.astype(np.float64))
    robot = data.robot_tip_in_probe_m(t) * 1e3
    if valid.sum() >= 2 and np.isfinite(robot).all():
        p = np.stack([lat_mm[valid], ax_mm[valid]], axis=1)
        r = robot[valid][:, [0, 2]]
        err = (p - p.mean(0)) - (r - r.mean(0))
        _scalars(rec, "series/error/lateral", t[valid], err[:, 0])
        _scalars(rec, "series/error/axial", t[valid], err[:, 1])
    # the tracked tip on the beamformed image (mm) and in the 3-D scene (base, via the probe pose)
    colors = np.where(valid[det, None], _COLORS["tracked"], _COLORS["invalid"]).astype(np.uint8)
    pts2 = np.stack([lat_mm[det], ax_mm[det]], axis=1)
    rec.send_columns("beamformed/tracked", indexes=[_times(t[det])],
                     columns=rr.Points2D.columns(positions=pts2, colors=colors, radii=np.full(len(pts2), 0.8)))
    finite = np.isfinite(robot).all(axis=1)
    rec.send_columns("beamformed/robot", indexes=[_times(t[finite])],
                     columns=rr.Points2D.columns(positions=robot[finite][:, [0, 2]],
                                                 radii=np.full(int(finite.sum()), 0.5)))
    rec.log("beamformed/robot", rr.Points2D.from_fields(colors=[_COLORS["robot"]]), static=True)
    if len(data.truth_t_ns):
        tm = data.truth_in_probe_m * 1e3
        _scalars(rec, "series/lateral/truth", data.truth_t_ns, tm[:, 0])
        _scalars(rec, "series/axial/truth", data.truth_t_ns, tm[:, 2])
        rec.send_columns("beamformed/truth", indexes=[_times(data.truth_t_ns)],
                         columns=rr.Points2D.columns(positions=tm[:, [0, 2]], radii=np.full(len(tm), 0.4)))
        rec.log("beamformed/truth", rr.Points2D.from_fields(colors=[_COLORS["truth"]]), static=True)
    if data.probe_in_base is not None and det.any():
        in_probe = np.stack([tip.lateral_m[det], np.zeros(int(det.sum())), tip.axial_m[det]], axis=1)
        in_base = data.probe_in_base.apply(in_probe)
        rec.send_columns("world/tracked_tip", indexes=[_times(t[det])],
                         columns=rr.Points3D.columns(positions=in_base, colors=colors,
                                                     radii=np.full(len(in_base), 0.0012)))
        if valid.any():
            vb = data.probe_in_base.apply(in_probe[valid[det]])
            rec.log("world/tracked_path", rr.Points3D(vb, colors=[_COLORS["tracked"]], radii=[0.0004]), static=True)


def _send_robot(rec: rr.RecordingStream, data: Recording) -> None:
    t, xyz = data.tool_tip_t_ns, data.tool_tip_in_base_m
    if not len(t):
        return
    rec.send_columns("world/robot_tip", indexes=[_times(t)],
                     columns=rr.Points3D.columns(positions=xyz, radii=np.full(len(t), 0.0015)))
    rec.log("world/robot_tip", rr.Points3D.from_fields(colors=[_COLORS["robot"]]), static=True)
    rec.log("world/robot_path", rr.LineStrips3D([xyz[::5]], colors=[_COLORS["robot"]], radii=[0.0002]), static=True)
    if data.probe_in_base is not None:
        in_probe = data.probe_in_base.inverse().apply(xyz) * 1e3
        _scalars(rec, "series/lateral/robot", t, in_probe[:, 0])
        _scalars(rec, "series/axial/robot", t, in_probe[:, 2])


def _send_events(rec: rr.RecordingStream, data: Recording) -> None:
    if not data.events:
        return
    t = [e.t_ns for e in data.events]
    rec.send_columns("events", indexes=[_times(t)], columns=rr.TextLog.columns(
        text=[f"{e.code}: {e.text}" for e in data.events],
        level=[str(_LEVEL.get(e.level, rr.TextLogLevel.INFO)) for e in data.events]))


# ---------------------------------------------------------------------------------------------
# Live streaming during a run
# ---------------------------------------------------------------------------------------------


class LiveListener:
    """A `FrameListener` that logs each frame to a Rerun stream, row by row (10 Hz)."""

    def __init__(self, stream: rr.RecordingStream, probe_in_base: RigidTransform | None,
                 beamform: bool = True) -> None:
        self.stream = stream
        self.probe_in_base = probe_in_base
        self._beamformer = BeamformedDisplay() if beamform else None
        self._placed = False
        _log_static(stream, probe_in_base)

    def __call__(self, record: Any) -> None:
        """`record` is a `hil.acquisition.FrameRecord`."""
        rec, frame, tip = self.stream, record.frame, record.result.tip
        rec.set_time(TIMELINE, timestamp=np.datetime64(int(record.pulse.t_ns), "ns"))
        rec.log("channel_data/image", rr.Image(frame.samples, color_model=rr.ColorModel.L))
        info = _InfoOf(frame)
        dets = record.result.detections
        rec.log("channel_data/detections", rr.Boxes2D(
            centers=[_channel_pixel(d.lateral_m, d.axial_m, info) for d in dets],
            half_sizes=[_box_half_size(info)] * len(dets), labels=[_det_label(d) for d in dets],
            colors=[_COLORS.get(d.label, _COLORS["source"]) for d in dets]))
        if self._beamformer is not None:
            img, lat, ax = self._beamformer.image(frame)
            if not self._placed:
                rec.log("beamformed/image", _placement(lat, ax), static=True)
                self._placed = True
            rec.log("beamformed/image", rr.Image(img, color_model=rr.ColorModel.L))
        color = _COLORS["tracked"] if tip.valid else _COLORS["invalid"]
        if tip.valid:
            rec.log("series/lateral/tracked", rr.Scalars(tip.lateral_m * 1e3))
            rec.log("series/axial/tracked", rr.Scalars(tip.axial_m * 1e3))
        if tip.detected:
            rec.log("beamformed/tracked", rr.Points2D([(tip.lateral_m * 1e3, tip.axial_m * 1e3)], colors=[color],
                                                      radii=[0.8]))
            if self.probe_in_base is not None:
                p = self.probe_in_base.apply(np.array([[tip.lateral_m, 0.0, tip.axial_m]]))
                rec.log("world/tracked_tip", rr.Points3D(p, colors=[color], radii=[0.0012]))
        rec.log("series/score", rr.Scalars(tip.score))
        rec.log("series/amplitude", rr.Scalars(tip.amplitude))
        rec.log("series/valid", rr.Scalars(float(tip.valid)))
        if record.truth_in_probe_m is not None:
            x, _, z = record.truth_in_probe_m
            rec.log("beamformed/truth", rr.Points2D([(x * 1e3, z * 1e3)], colors=[_COLORS["truth"]], radii=[0.4]))
            rec.log("series/lateral/truth", rr.Scalars(x * 1e3))
            rec.log("series/axial/truth", rr.Scalars(z * 1e3))

    def close(self) -> None:
        self.stream.flush()


class _InfoOf:
    """A frame's acquisition settings under the FrameInfo field names."""

    def __init__(self, frame: ChannelFrame) -> None:
        self.element_pitch_m = frame.element_pitch_m
        self.n_channels = frame.n_channels
        self.sound_speed_m_s = frame.sound_speed_m_s
        self.t0_s = frame.t0_s
        self.fs_hz = frame.fs_hz


def live_listener(probe_in_base: RigidTransform | None = None, *, stream: rr.RecordingStream | None = None,
                  spawn: bool = True, url: str | None = None, beamform: bool = True,
                  recording_name: str | None = None) -> LiveListener:
    """A listener streaming each frame to a viewer; append it to `Acquisition.listeners`.

    Without `stream`, one is made: `url` connects to a running viewer or `rerun --serve-web`
    (gRPC, e.g. "rerun+http://127.0.0.1:9876/proxy"); otherwise `spawn=True` starts a native
    viewer. The default blueprint goes with it. Call `.close()` after the run to flush.
    """
    if stream is None:
        stream = rr.RecordingStream(APPLICATION_ID, send_properties=False)
        if url is not None:
            stream.connect_grpc(url, default_blueprint=blueprint(probe_in_base))
        elif spawn:
            stream.spawn(default_blueprint=blueprint(probe_in_base))
        if recording_name:
            stream.send_recording_name(recording_name)
    return LiveListener(stream, probe_in_base, beamform=beamform)
