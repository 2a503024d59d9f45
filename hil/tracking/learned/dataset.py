"""Simulated training and test sets for the learned detector, written as .npz shards.

Variants (the study's comparison):
- `amplitude_aware`: Table I ranges (`sim_backends.acoustics.random_scene`): sound speed
  1440-1640 m/s, axial 20-100 mm, lateral -74.3..74.3 mm, 0-1 reflection artifact, channel SNR
  -5..2 dB, diameter 0.9-2.1 mm, source amplitude 0.7-1.1, artifact amplitude 0.01-0.5 (0.77-1.05
  in 5 % of artifacts): sources and artifacts differ in amplitude.
- `point_source`: the earlier model's data: 0.1 mm sources, and artifacts drawn from the same
  amplitude range as the sources (0.7-1.1), so amplitude does not tell them apart.

On-disk format (a folder):
- `manifest.json`: {"format": "hil-pa-dataset-v1", "variant", "seed", "frames", "shards": [file
  names], "geometry": {n_elements, pitch_m, fs_hz, n_samples, ...}};
- `shard-00000.npz`, ... (uncompressed; noisy int16 does not compress), each holding
  - `channel_data` int16 [N, S, C]: the frames, row = time sample, column = element (element i at
    lateral (i - (C - 1) / 2) * pitch, depth 0);
  - `fs_hz` float64 scalar, `element_pitch_m` float64 scalar;
  - `sound_speed_m_s` float64 [N]: the medium's speed, a label like the positions (a real rig never
    knows it); `assumed_sound_speed_m_s` float64 [N]: what the scanner's sequence assumes, the
    header a detector is given (1540 m/s unless `hil dataset --assumed-sound-speed` says otherwise;
    shards written before the field read as 1540);
  - `t0_s` float64 [N] (time of sample 0 after the pulse), `snr_db` float64 [N];
  - labels, one row per source or artifact: `label_frame` int32 [M] (frame index in the shard),
    `label_class` int8 [M] (0 source, 1 artifact), `label_lateral_m`, `label_axial_m` float64 [M]
    (the centre of a source; the apex of an artifact: reflector lateral, reflector axial + shift),
    `label_amplitude`, `label_diameter_m` float64 [M].

Shard k is rendered from `numpy.random.default_rng([seed, k])`, so a dataset is reproducible
from its seed, whatever the shard size of other runs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from sim_backends.acoustics import (
    Absorber,
    ProbeGeometry,
    ReflectionArtifact,
    Scene,
    Sphere,
    random_reflection,
    random_scene,
    render_frames,
)

__all__ = [
    "FORMAT",
    "VARIANTS",
    "Shard",
    "Variant",
    "iter_shards",
    "load_manifest",
    "load_shard",
    "point_source_scene",
    "scene_labels",
    "write_dataset",
]

FORMAT = "hil-pa-dataset-v1"
Variant = Literal["amplitude_aware", "point_source"]
VARIANTS: tuple[Variant, ...] = ("amplitude_aware", "point_source")
CLASS_SOURCE, CLASS_ARTIFACT = 0, 1
DEFAULT_SHARD_FRAMES = 2000
DEFAULT_ASSUMED_SOUND_SPEED_M_S = 1540.0   # the Vantage sequence default (Resource.Parameters.speedOfSound)


def point_source_scene(rng: np.random.Generator) -> Scene:
    """The point-source model's data: 0.1 mm sources; artifacts as bright as sources (0.7-1.1)."""
    c = 1440.0 + 6.0 * float(rng.integers(0, 34))
    lateral = (-743 + float(rng.integers(0, 1487))) * 0.1e-3
    axial = (100 + float(rng.integers(0, 401))) * 0.2e-3
    source = Sphere(lateral, axial, 0.1e-3, float(rng.uniform(0.7, 1.1)))
    absorbers: list[Absorber] = [source]
    if rng.integers(0, 2):
        absorbers.append(random_reflection(source, float(rng.uniform(0.7, 1.1)), rng))
    return Scene(tuple(absorbers), c, float(rng.uniform(-5.0, 2.0)))


SCENE_MAKERS: dict[str, Callable[[np.random.Generator], Scene]] = {
    "amplitude_aware": random_scene,
    "point_source": point_source_scene,
}


def scene_labels(scene: Scene) -> list[tuple[int, float, float, float, float]]:
    """(class, lateral_m, axial_m, amplitude, diameter_m) of every source and artifact (not clutter)."""
    rows = []
    for a in scene.absorbers:
        if isinstance(a, ReflectionArtifact):
            cls = CLASS_ARTIFACT
        elif a.kind == "source":
            cls = CLASS_SOURCE
        else:
            continue
        lat, ax = a.label_m
        rows.append((cls, lat, ax, a.amplitude, a.diameter_m))
    return rows


@dataclass
class Shard:
    """One shard in memory (see the module docstring for the fields)."""

    channel_data: npt.NDArray[np.int16]
    fs_hz: float
    element_pitch_m: float
    sound_speed_m_s: npt.NDArray[np.float64]
    t0_s: npt.NDArray[np.float64]
    snr_db: npt.NDArray[np.float64]
    label_frame: npt.NDArray[np.int32]
    label_class: npt.NDArray[np.int8]
    label_lateral_m: npt.NDArray[np.float64]
    label_axial_m: npt.NDArray[np.float64]
    label_amplitude: npt.NDArray[np.float64]
    label_diameter_m: npt.NDArray[np.float64]
    assumed_sound_speed_m_s: npt.NDArray[np.float64] | None = None   # None: every frame at the default

    def __post_init__(self) -> None:
        if self.assumed_sound_speed_m_s is None:
            self.assumed_sound_speed_m_s = np.full(self.n_frames, DEFAULT_ASSUMED_SOUND_SPEED_M_S)

    def header_speed_m_s(self, frame: int) -> float:
        """The speed frame `frame`'s header carries: the scanner's assumption, never the medium's."""
        assert self.assumed_sound_speed_m_s is not None
        return float(self.assumed_sound_speed_m_s[frame])

    def frame(self, f: int) -> ChannelFrame:
        """Frame `f` as the scanner would send it: its samples, rate, header speed, pitch and t0."""
        return ChannelFrame(self.channel_data[f], self.fs_hz, self.header_speed_m_s(f), self.element_pitch_m,
                            float(self.t0_s[f]), f, f, 0)

    @property
    def n_frames(self) -> int:
        return int(self.channel_data.shape[0])

    def labels_of(self, frame: int) -> npt.NDArray[np.int64]:
        """Indices of the label rows of one frame."""
        return np.flatnonzero(self.label_frame == frame)


def render_shard(geometry: ProbeGeometry, variant: str, seed: int, index: int, n_frames: int,
                 keep: Callable[[Scene], bool] | None = None,
                 assumed_sound_speed_m_s: float = DEFAULT_ASSUMED_SOUND_SPEED_M_S) -> Shard:
    """`n_frames` frames of the variant's scenes; with `keep`, only scenes it accepts (drawn until enough are)."""
    rng = np.random.default_rng([seed, index])
    make = SCENE_MAKERS[variant]
    scenes: list[Scene] = []
    while len(scenes) < n_frames:
        scene = make(rng)
        if keep is None or keep(scene):
            scenes.append(scene)
    data = render_frames(geometry, scenes, rng)
    rows = [(f, *lab) for f, s in enumerate(scenes) for lab in scene_labels(s)]
    table = np.array(rows, dtype=np.float64).reshape(-1, 6)
    return Shard(
        channel_data=data,
        fs_hz=geometry.fs_hz,
        element_pitch_m=geometry.pitch_m,
        sound_speed_m_s=np.array([s.sound_speed_m_s for s in scenes], dtype=np.float64),
        t0_s=np.array([s.t0_s for s in scenes], dtype=np.float64),
        snr_db=np.array([np.nan if s.snr_db is None else s.snr_db for s in scenes], dtype=np.float64),
        **label_columns(table),
        assumed_sound_speed_m_s=np.full(len(scenes), assumed_sound_speed_m_s, dtype=np.float64),
    )


def save_shard(path: Path, shard: Shard) -> None:
    with path.open("wb") as fh:
        np.savez(fh, **asdict(shard))


def load_shard(path: Path) -> Shard:
    with np.load(path) as z:
        return Shard(
            channel_data=z["channel_data"],
            fs_hz=float(z["fs_hz"]),
            element_pitch_m=float(z["element_pitch_m"]),
            sound_speed_m_s=z["sound_speed_m_s"],
            t0_s=z["t0_s"],
            snr_db=z["snr_db"],
            label_frame=z["label_frame"],
            label_class=z["label_class"],
            label_lateral_m=z["label_lateral_m"],
            label_axial_m=z["label_axial_m"],
            label_amplitude=z["label_amplitude"],
            label_diameter_m=z["label_diameter_m"],
            assumed_sound_speed_m_s=z["assumed_sound_speed_m_s"] if "assumed_sound_speed_m_s" in z.files else None,
        )


def load_manifest(folder: Path) -> dict[str, object]:
    """The manifest of a dataset folder; ValueError naming the file when it is missing or wrong."""
    path = folder / "manifest.json"
    if not path.is_file():
        raise ValueError(f"{path}: no dataset manifest (write one with `hil dataset`)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: format is not {FORMAT!r}")
    shards = manifest.get("shards")
    if not isinstance(shards, list) or not shards:
        raise ValueError(f"{path}: field 'shards' must be a non-empty list")
    for name in shards:
        if not (folder / str(name)).is_file():
            raise ValueError(f"{path}: shard {name!r} is missing")
    return manifest


def iter_shards(folder: Path) -> Iterator[Shard]:
    manifest = load_manifest(folder)
    for name in manifest["shards"]:  # type: ignore[attr-defined]
        yield load_shard(folder / str(name))


def label_columns(table: npt.NDArray[np.float64]) -> dict[str, Any]:
    """A shard's label fields from a (labels, 6) table: frame, class, lateral, axial, amplitude, diameter."""
    return {"label_frame": table[:, 0].astype(np.int32), "label_class": table[:, 1].astype(np.int8),
            "label_lateral_m": table[:, 2].copy(), "label_axial_m": table[:, 3].copy(),
            "label_amplitude": table[:, 4].copy(), "label_diameter_m": table[:, 5].copy()}


def write_shards(out: Path, n_frames: int, shard_frames: int, render: Callable[[int, int], Shard],
                 progress: Callable[[int], None] | None = None) -> list[str]:
    """`render(index, count)` for each shard of `n_frames`, saved into `out` (created); the shard files' names."""
    out.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    done = 0
    for index in range(math.ceil(n_frames / shard_frames)):
        count = min(shard_frames, n_frames - done)
        name = f"shard-{index:05d}.npz"
        save_shard(out / name, render(index, count))
        names.append(name)
        done += count
        if progress is not None:
            progress(done)
    return names


def write_dataset(
    out: Path,
    n_frames: int,
    seed: int,
    variant: str = "amplitude_aware",
    shard_frames: int = DEFAULT_SHARD_FRAMES,
    geometry: ProbeGeometry | None = None,
    progress: Callable[[int], None] | None = None,
    assumed_sound_speed_m_s: float = DEFAULT_ASSUMED_SOUND_SPEED_M_S,
) -> dict[str, object]:
    """Render `n_frames` into `out` (created); returns the manifest. `progress(frames_done)`."""
    if variant not in SCENE_MAKERS:
        raise ValueError(f"variant must be one of {', '.join(SCENE_MAKERS)}, not {variant!r}")
    if n_frames < 1 or shard_frames < 1:
        raise ValueError("frames and shard size must be positive")
    geometry = geometry or ProbeGeometry()
    names = write_shards(out, n_frames, shard_frames, lambda index, count: render_shard(
        geometry, variant, seed, index, count, assumed_sound_speed_m_s=assumed_sound_speed_m_s), progress)
    manifest: dict[str, object] = {
        "format": FORMAT,
        "variant": variant,
        "seed": seed,
        "frames": n_frames,
        "shard_frames": shard_frames,
        "shards": names,
        "assumed_sound_speed_m_s": assumed_sound_speed_m_s,
        "geometry": asdict(geometry),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
