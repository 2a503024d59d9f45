"""`hil dataset --rig RIG`: labelled training frames of a simulated rig's own world.

Why: Table I frames hold one sphere in a homogeneous medium; a bench adds an extended tip, its
holder, a wall's mirror images, a lens, a noise floor. A detector trained only on Table I frames
has never seen such a world. These frames are the rig's world as `hil evaluate --rig` renders it
(`rig_world`: the tip at random points of the image plane inside the workspace box,
`SimWorld.frame_at`), labelled in full from the world's truth:

- the source: the geometric tool tip (what a run is scored against, and what a recorded frame is
  labelled with), its amplitude and the tip's diameter;
- artifacts: the holder's weak absorber, the mirror image of the tip and of the holder across
  every reflector of the scene, and each random reflection artifact, each at its own position;
- `sound_speed_m_s`: the mean speed along the path to the tip (the medium's, through the rig's
  layers: `acoustics.path_sound_speed_m_s`), which places the label's arrival where the frame has
  it; without layers it is the medium's speed. A label only: the header (`assumed_sound_speed_m_s`)
  is the rig's assumed speed, as a scanner would write it.

Each frame has its own world: the per-run draws (element gains, the aberration screen and its
drift phase, the pulse's energy, the random reflections) come from a world seed drawn per frame,
`WORLD_SEED_BASE` or more, so no frame shares a random stream with a run's world (seeds 0-5 of
the sweeps, 12345 of `hil evaluate --rig`). With `jitter` (`RigJitter`, the default for `--rig`)
each frame's geometry also varies within what a lab does not know exactly of its bench, so that
a detector trained on these frames is not tuned to one exact bench.

Shard k is rendered from `numpy.random.default_rng([seed, k])`, as `hil dataset` does; the shards
have the `hil dataset` format, and the manifest adds `"world": "rig"`, the rig's name and file
name, the jitter's bounds and the tip region.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from hil.tracking.learned.dataset import CLASS_ARTIFACT, CLASS_SOURCE, FORMAT, Shard, label_columns, write_shards
from hil.tracking.learned.rig_world import TIP_AXIAL_M, TIP_LATERAL_M, draw_tip, make_world
from sim_backends.acoustics import ProbeGeometry, ReflectionArtifact, Sphere, path_sound_speed_m_s
from sim_backends.settings import ReflectorSpec, SimSettings
from sim_backends.world import mirror_images

__all__ = ["RIG_WORLD", "WORLD_SEED_BASE", "RigJitter", "is_rig_world", "jittered_settings", "render_rig_shard",
           "write_rig_dataset"]

RIG_WORLD = "rig"                  # the manifest's "world" of these datasets
WORLD_SEED_BASE = 1_000_000        # every frame's world seed is at least this: never a run's seed
REFLECTOR_MARGIN_M = 2e-3          # a tip lies at least this far on the probe's side of a wall


@dataclass(frozen=True)
class RigJitter:
    """How far each quantity of a bench that a lab does not know exactly is varied, per frame.

    Factors marked log-uniform are drawn uniformly in log (as likely halved as doubled); the
    others uniformly. Quantities a rig file does not have (no holder, no wall) stay absent.
    """

    holder_offset_mm: float = 1.0                               # +- along the tool axis
    holder_amplitude_factor: tuple[float, float] = (0.5, 2.0)   # log-uniform, on the holder's range
    reflector_distance_fraction: float = 0.3                    # +- of each wall's distance from the probe
    layer_thickness_fraction: float = 0.3                       # +- of each layer's thickness
    sound_speed_m_s: float = 15.0                               # +- the medium's (water: about 3 m/s per degC)
    aberration_rms_factor: tuple[float, float] = (0.5, 1.5)
    noise_floor_factor: tuple[float, float] = (0.5, 2.0)        # log-uniform
    tool_tilt_deg: float = 3.0                                   # the tool axis tilted up to this, any direction
    elevation_mm: float = 1.0                                    # the tip off the image plane, +-


def is_rig_world(manifest: dict[str, object]) -> bool:
    """Whether a dataset manifest is one of `hil dataset --rig`'s."""
    return manifest.get("world") == RIG_WORLD


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def jittered_settings(base: SimSettings, jitter: RigJitter, rng: np.random.Generator) -> SimSettings:
    """The rig's world settings with each uncertain quantity drawn within `jitter`'s bounds."""
    j = jitter
    update: dict[str, Any] = {
        "sound_speed_m_s": base.sound_speed_m_s + float(rng.uniform(-j.sound_speed_m_s, j.sound_speed_m_s)),
        "noise_floor_counts": base.noise_floor_counts * _log_uniform(rng, *j.noise_floor_factor),
        "aberration": base.aberration.model_copy(
            update={"rms_ns": base.aberration.rms_ns * float(rng.uniform(*j.aberration_rms_factor))}),
        "layers": [layer.model_copy(update={"thickness_mm": layer.thickness_mm * float(
            rng.uniform(1 - j.layer_thickness_fraction, 1 + j.layer_thickness_fraction))}) for layer in base.layers],
        "reflectors": [_moved_reflector(r, float(rng.uniform(1 - j.reflector_distance_fraction,
                                                              1 + j.reflector_distance_fraction)))
                       for r in base.reflectors],
    }
    tool = base.tool
    if tool is not None and tool.holder is not None:
        h = tool.holder
        factor = _log_uniform(rng, *j.holder_amplitude_factor)
        holder = h.model_copy(update={
            "offset_mm": max(0.1, h.offset_mm + float(rng.uniform(-j.holder_offset_mm, j.holder_offset_mm))),
            "amplitude": (h.amplitude[0] * factor, h.amplitude[1] * factor)})
        update["tool"] = tool.model_copy(update={"holder": holder})
    return base.model_copy(update=update)


def _moved_reflector(reflector: ReflectorSpec, factor: float) -> ReflectorSpec:
    """The wall with its point moved along the line from the probe: its plane's distance times `factor`."""
    return reflector.model_copy(update={"point_mm": tuple(float(v) * factor for v in reflector.point_mm)})


def _tilted(tool_rotvec: np.ndarray, tilt_deg: float, rng: np.random.Generator) -> np.ndarray:
    """The tool's rotation vector tilted by up to `tilt_deg` about a random axis across the tool."""
    if tilt_deg <= 0:
        return tool_rotvec
    tool = Rotation.from_rotvec(tool_rotvec)
    azimuth = float(rng.uniform(0.0, 2 * math.pi))
    angle = math.radians(float(rng.uniform(0.0, tilt_deg)))
    tilt = Rotation.from_rotvec(angle * np.array([math.cos(azimuth), math.sin(azimuth), 0.0]))
    return np.asarray((tool * tilt).as_rotvec(), dtype=np.float64)       # tilted in the tool's own frame


def _frame_labels(absorbers: list[Any], settings: SimSettings) -> list[tuple[int, float, float, float, float]]:
    """(class, lateral_m, axial_m, amplitude, diameter_m): the geometric tip as the source; the holder, the
    tip's and the holder's mirror images and the random reflections as artifacts."""
    spheres = [a for a in absorbers if isinstance(a, Sphere)]
    tip = next(a for a in spheres if a.kind == "source")          # the first tip sphere sits on the tip
    holders = [a for a in spheres if a.kind == "holder"]
    rows = [(CLASS_SOURCE, tip.lateral_m, tip.axial_m, tip.amplitude, tip.diameter_m)]
    for a in [*holders, *mirror_images([tip, *holders], settings.reflectors)]:
        rows.append((CLASS_ARTIFACT, a.lateral_m, a.axial_m, a.amplitude, a.diameter_m))
    for a in absorbers:
        if isinstance(a, ReflectionArtifact):
            lat, ax = a.label_m
            rows.append((CLASS_ARTIFACT, lat, ax, a.amplitude, a.diameter_m))
    return rows


def render_rig_shard(rig: Any, seed: int, index: int, n_frames: int, jitter: RigJitter | None) -> Shard:
    """`n_frames` labelled frames of the rig's world, from `default_rng([seed, index])`."""
    from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation

    sim: SimSettings = rig.sim
    rng = np.random.default_rng([seed, index])
    tool_rotvec = np.asarray(rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg)),
                             dtype=np.float64)
    frames, speeds, headers, snrs = [], [], [], []
    rows: list[tuple[float, ...]] = []
    for f in range(n_frames):
        settings = jittered_settings(sim, jitter, rng) if jitter is not None else sim
        world_seed = WORLD_SEED_BASE + int(rng.integers(0, 2**31))
        rotvec = _tilted(tool_rotvec, jitter.tool_tilt_deg, rng) if jitter is not None else tool_rotvec
        world = make_world(settings, rotvec, world_seed)
        tip = draw_tip(world, rig, rng, elevation_m=1e-3 * jitter.elevation_mm if jitter is not None else 0.0,
                       min_reflector_distance_m=REFLECTOR_MARGIN_M)
        drift_s = settings.aberration.drift_period_s
        t_ns = int(rng.uniform(0.0, drift_s if drift_s > 0 else 1.0) * 1e9)
        pulse_id = 1
        frame = world.frame_at(tip, pulse_id, t_ns)
        absorbers, snr_db = world.scene_at(tip, pulse_id)     # the same draws frame_at rendered
        snrs.append(np.nan if snr_db is None else snr_db)
        frames.append(frame.samples)
        speeds.append(path_sound_speed_m_s(tip[2], settings.sound_speed_m_s, world.layers))
        headers.append(frame.sound_speed_m_s)
        rows.extend((f, *lab) for lab in _frame_labels(absorbers, settings))
    table = np.array(rows, dtype=np.float64).reshape(-1, 6)
    g = world.geometry
    return Shard(
        channel_data=np.stack(frames).astype(np.int16),
        fs_hz=g.fs_hz,
        element_pitch_m=g.pitch_m,
        sound_speed_m_s=np.asarray(speeds, dtype=np.float64),
        t0_s=np.zeros(n_frames),
        snr_db=np.asarray(snrs, dtype=np.float64),
        **label_columns(table),
        assumed_sound_speed_m_s=np.asarray(headers, dtype=np.float64),
    )


def write_rig_dataset(rig: Any, rig_file_name: str, out: Path, n_frames: int, seed: int,
                      shard_frames: int, jitter: RigJitter | None,
                      progress: Callable[[int], None] | None = None) -> dict[str, object]:
    """Render `n_frames` of the rig's world into `out` (created); returns the manifest."""
    if rig.sim is None:
        raise ValueError("not a simulated rig (no sim section)")
    if n_frames < 1 or shard_frames < 1:
        raise ValueError("frames and shard size must be positive")
    names = write_shards(out, n_frames, shard_frames,
                         lambda index, count: render_rig_shard(rig, seed, index, count, jitter), progress)
    manifest: dict[str, object] = {
        "format": FORMAT,
        "variant": "amplitude_aware",        # sources and artifacts labelled whatever their amplitude
        "world": RIG_WORLD,
        "rig": rig.name,
        "rig_file": rig_file_name,
        "seed": seed,
        "frames": n_frames,
        "shard_frames": shard_frames,
        "shards": names,
        "assumed_sound_speed_m_s": rig.sim.assumed_sound_speed_m_s,
        "medium_sound_speed_m_s": rig.sim.sound_speed_m_s,
        "label_sound_speed": "the mean speed along the path to the tip, through the rig's layers",
        "tip_region_m": {"lateral": list(TIP_LATERAL_M), "axial": list(TIP_AXIAL_M),
                         "elevation_half_width": 1e-3 * jitter.elevation_mm if jitter is not None else 0.0,
                         "inside": "the rig's workspace box"},
        "world_seed_base": WORLD_SEED_BASE,
        "jitter": asdict(jitter) if jitter is not None else None,
        "geometry": asdict(ProbeGeometry()),      # the geometry SimWorld renders with
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
