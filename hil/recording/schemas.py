"""ROS 2 message definitions of every recorded topic, as embedded in the MCAP schemas.

Each schema carries its dependencies (the `MSG:` sections), so any ROS 2 tool decodes the file
without this project installed, custom `hil_msgs` types included.
"""

from __future__ import annotations

_SEPARATOR = "=" * 80

_DEFS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n"
    ),
    "geometry_msgs/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point\n",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n"
    ),
    "hil_msgs/TipEstimate": (
        "std_msgs/Header header     # stamp = the frame's pulse time, frame_id = probe\n"
        "uint64 frame_sequence      # the scanner frame it came from\n"
        "bool detected              # a source was detected in this frame\n"
        "bool valid                 # passed the validity rule: this is a tracked position\n"
        "float64 lateral_m          # probe x\n"
        "float64 axial_m            # probe z\n"
        "float32 score              # detector confidence of the chosen detection, 0..1\n"
        "float32 amplitude          # normalised signal amplitude at the chosen detection, 0..1\n"
        "string detector            # which detector produced it\n"
        "float64 sound_speed_m_s    # the speed of sound this tip was placed with (estimated, or the assumed one)\n"
    ),
    "hil_msgs/FrameInfo": (
        "std_msgs/Header header     # stamp = the laser pulse time (host clock), frame_id = probe\n"
        "uint64 frame_counter       # the scanner's running frame number\n"
        "uint64 pulse_id            # the laser pulse this frame recorded (the trigger box's id when paired)\n"
        "int64 scanner_stamp_ns     # the scanner's own trigger time, before clock correction\n"
        "float64 fs_hz              # sampling frequency\n"
        "float64 sound_speed_m_s    # sound speed the scanner assumes\n"
        "float64 element_pitch_m    # element pitch\n"
        "float64 t0_s               # time of sample 0 after the pulse\n"
        "uint32 n_samples\n"
        "uint32 n_channels\n"
        "uint64 scanner_pulse_id    # the pulse id the scanner sent (its own count plus its offset)\n"
        "bool pulse_paired          # a trigger-box pulse agreed with the frame's stamp (else: the scanner's)\n"
    ),
    "hil_msgs/LaserPulse": "std_msgs/Header header\nuint64 pulse_id\nfloat32 energy_mj\n",
    "hil_msgs/Detection": (
        "string label               # source or artifact\n"
        "float64 lateral_m          # probe x\n"
        "float64 axial_m            # probe z\n"
        "float32 score\n"
        "float32 amplitude\n"
        "float64 sound_speed_m_s    # the medium's speed this detection's arrival times gave; NaN: none\n"
    ),
    "hil_msgs/DetectionArray": (
        "std_msgs/Header header\nuint64 frame_sequence\nstring detector\nhil_msgs/Detection[] detections\n"
        "int32 chosen               # index of the detection tracked as the tip; -1: none\n"
    ),
    "hil_msgs/Event": (
        "std_msgs/Header header\n"
        "string level               # info, warning, error\n"
        "string code                # short and stable: sweep_start, abort, ...\n"
        "string text                # for a person\n"
    ),
}


def _dependencies(name: str, seen: list[str]) -> None:
    for line in _DEFS[name].splitlines():
        field_type = line.split("#")[0].strip().split(" ")[0].removesuffix("[]")
        if "/" in field_type and field_type not in seen:
            seen.append(field_type)
            _dependencies(field_type, seen)


def schema_text(name: str) -> str:
    """The full ros2msg text of `name` (e.g. "tf2_msgs/TFMessage") with its dependencies."""
    deps: list[str] = []
    _dependencies(name, deps)
    parts = [_DEFS[name]]
    parts += [f"{_SEPARATOR}\nMSG: {dep}\n{_DEFS[dep]}" for dep in deps]
    return "\n".join(parts)


def ros_type_name(name: str) -> str:
    """The datatype as MCAP's ros2 profile names it: `pkg/msg/Type`."""
    pkg, typ = name.split("/")
    return f"{pkg}/msg/{typ}"


TOPIC_TYPES: dict[str, str] = {
    "/tf": "tf2_msgs/TFMessage",
    "/tf_static": "tf2_msgs/TFMessage",
    "/scanner/channel_data": "sensor_msgs/Image",
    "/scanner/frame_info": "hil_msgs/FrameInfo",
    "/laser/pulse": "hil_msgs/LaserPulse",
    "/detection/detections": "hil_msgs/DetectionArray",
    "/tracking/tip": "hil_msgs/TipEstimate",
    "/events": "hil_msgs/Event",
    "/sim/truth": "geometry_msgs/PointStamped",
    # optional (protocol `recording: {previews: true}`): mono8 images Foxglove shows as they are
    "/scanner/channel_preview": "sensor_msgs/Image",
    "/tracking/beamformed": "sensor_msgs/Image",
}
