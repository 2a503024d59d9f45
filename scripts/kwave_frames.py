"""Photoacoustic channel-data frames from k-Wave, an independent simulator, in `hil-pa-dataset-v1`.

Why this exists: the learned detector is trained on frames from the project's own analytic
forward model (`sim_backends/acoustics.py`). Testing it only on frames from that same model
cannot reveal what the model leaves out, so this script renders a small validation set with
k-Wave (`k-wave-python`, its pure-NumPy k-space pseudospectral solver) and writes it in the
project's dataset format, for `hil evaluate --data ...`.

It never runs in CI: it needs `k-wave-python` (not a project dependency) and takes about a
minute per simulation. Run it from its own virtual environment, which is all it needs; it
imports nothing from the repository, so the few probe constants are repeated here:

    python3.11 -m venv kwave_venv && kwave_venv/bin/pip install k-wave-python numpy scipy
    OMP_NUM_THREADS=1 kwave_venv/bin/python scripts/kwave_frames.py --out KWAVE_OUT

Per frame: a 2-D homogeneous lossless medium (sound speed c, density 1000 kg/m^3); initial
pressure = a uniform disc (diameter d, amplitude A; anti-aliased by 8x8 sub-cell coverage, then
k-Wave's default Blackman smoothing of p0); the sensor is the grid row z = 0, and each of the 64
elements (lateral (i - 31.5) * 0.3 mm) is the exact average over its 0.25 mm width of the
band-limited (sinc-interpolated) row, via sine integrals. The domain is fitted per simulation
to the disc and the aperture (plus margins) with a 20-point PML outside it. Traces are recorded
at an integer multiple m of 11.88 MHz (so resampling is decimation after the band-limiting
impulse response), convolved (zero phase, in the frequency domain) with the probe's impulse
response (Gaussian-windowed cosine, 2.7 MHz, -6 dB fractional bandwidth 0.74), scaled so that
an amplitude-1 disc of the same d / c at 40 mm on axis peaks at 2000 counts (calibration sims,
cached in calibration.json), noised as k-Wave's addNoise 'rms' (std = rms(noiseless) /
10^(SNR/20)), rounded and clipped to 14-bit signed int16. Sample n is at n / fs after the pulse.

A reflection artifact (50 % of frames) follows the study's construction: a second disc at the
reflector, simulated on its own (the medium is linear), amplitude A_art, its traces delayed by
the source-reflector distance / c; label (reflector lateral, reflector axial + distance).

Outputs, in --out: ds/ (manifest.json + shard-00000.npz, rewritten after every frame, so a
partial run is usable), noiseless.npz (float32 counts before noise and rounding), log.txt.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import urllib.request
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402  (after the thread limits above)
from scipy.special import sici  # noqa: E402


def _no_download(*_args, **_kwargs):
    raise TimeoutError("binary download disabled: only the pure-Python solver is used")


# k-wave-python downloads its C++ binaries at import time and only tolerates TimeoutError.
urllib.request.urlretrieve = _no_download

from kwave import __version__ as KWAVE_VERSION  # noqa: E402
from kwave.kgrid import kWaveGrid  # noqa: E402
from kwave.kmedium import kWaveMedium  # noqa: E402
from kwave.ksensor import kSensor  # noqa: E402
from kwave.ksource import kSource  # noqa: E402
from kwave.kspaceFirstOrder import kspaceFirstOrder  # noqa: E402

# --- P4-2v constants (repeated from sim_backends.acoustics.ProbeGeometry) ---------------------
N_ELEMENTS = 64
PITCH_M = 0.3e-3
ELEMENT_WIDTH_M = 0.25e-3
FS_HZ = 11.88e6
N_SAMPLES = 1024
F0_HZ = 2.7e6
FRACTIONAL_BANDWIDTH = 0.74
REFERENCE_DISTANCE_M = 40e-3
ADC_COUNTS_PER_UNIT = 2000.0
ADC_BITS = 14
IR_SIGMA_S = math.sqrt(2 * math.log(2)) / (math.pi * FRACTIONAL_BANDWIDTH * F0_HZ)
ELEMENT_X_M = (np.arange(N_ELEMENTS) - (N_ELEMENTS - 1) / 2) * PITCH_M
HALF_APERTURE_M = N_ELEMENTS * PITCH_M / 2

GEOMETRY = {
    "n_elements": N_ELEMENTS,
    "pitch_m": PITCH_M,
    "element_width_m": ELEMENT_WIDTH_M,
    "fs_hz": FS_HZ,
    "n_samples": N_SAMPLES,
    "centre_frequency_hz": F0_HZ,
    "fractional_bandwidth": FRACTIONAL_BANDWIDTH,
    "reference_distance_m": REFERENCE_DISTANCE_M,
    "adc_counts_per_unit": ADC_COUNTS_PER_UNIT,
    "adc_bits": ADC_BITS,
}

# --- Simulation settings -------------------------------------------------------------------------
PML = 20
CFL_MAX = 0.32
SENSOR_MARGIN_M = 4.5e-3       # row recorded beyond the aperture edge, for the sinc interpolation
DOMAIN_MARGIN_M = 3.0e-3       # free space around a disc
TAIL_S = 6e-6                  # recorded after the latest arrival (IR support is 0.75 us)
DENSITY = 1000.0
CAL_C = 1540.0
CAL_D_MM = (0.8, 1.1, 1.4, 1.7, 2.0, 2.3)   # covers d / c of 0.9..2.1 mm at 1440..1640 m/s


def _fast_len(n: int) -> int:
    """Smallest m >= n whose prime factors are 2, 3, 5, 7 (fast FFTs)."""
    m = n
    while True:
        k = m
        for p in (2, 3, 5, 7):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def _disc_coverage(z0: np.ndarray, x0: np.ndarray, cz: float, cx: float, radius: float, dx: float) -> np.ndarray:
    """Fraction of each cell (centred on the grid points) inside the disc, by 8x8 sub-samples."""
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    out = np.zeros((z0.size, x0.size))
    iz = np.flatnonzero(np.abs(z0 - cz) <= radius + dx)
    ix = np.flatnonzero(np.abs(x0 - cx) <= radius + dx)
    zz = z0[iz][:, None, None, None] + sub[None, None, :, None] * dx
    xx = x0[ix][None, :, None, None] + sub[None, None, None, :] * dx
    inside = (zz - cz) ** 2 + (xx - cx) ** 2 <= radius**2
    out[np.ix_(iz, ix)] = inside.mean(axis=(2, 3))
    return out


def _element_weights(row_x: np.ndarray, dx: float) -> np.ndarray:
    """(elements, row points): average over each element's width of the sinc-interpolated row."""
    a = ELEMENT_X_M[:, None] - ELEMENT_WIDTH_M / 2 - row_x[None, :]
    b = ELEMENT_X_M[:, None] + ELEMENT_WIDTH_M / 2 - row_x[None, :]
    si_b, _ = sici(np.pi * b / dx)
    si_a, _ = sici(np.pi * a / dx)
    return (dx / (np.pi * ELEMENT_WIDTH_M)) * (si_b - si_a)


def simulate_disc(
    lateral_m: float, axial_m: float, diameter_m: float, c: float, dx: float, m: int
) -> tuple[np.ndarray, dict]:
    """Element traces (fine rate m * FS_HZ, t = k / (m FS_HZ)) of a unit-amplitude disc: (elements, Nt)."""
    r = diameter_m / 2
    x_lo = min(-HALF_APERTURE_M - SENSOR_MARGIN_M, lateral_m - r - DOMAIN_MARGIN_M)
    x_hi = max(HALF_APERTURE_M + SENSOR_MARGIN_M, lateral_m + r + DOMAIN_MARGIN_M)
    z_hi = axial_m + r + DOMAIN_MARGIN_M
    nx = _fast_len(math.ceil((x_hi - x_lo) / dx) + 1 + 2 * PML) - 2 * PML
    nz = _fast_len(math.ceil(z_hi / dx) + 1 + 2 * PML) - 2 * PML
    x0 = x_lo + np.arange(nx) * dx
    z0 = np.arange(nz) * dx                      # row 0 is the sensor line z = 0
    dt = 1.0 / (m * FS_HZ)
    far = max(math.hypot(lateral_m - x, axial_m) for x in (ELEMENT_X_M[0], ELEMENT_X_M[-1]))
    nt = math.ceil(((far + r) / c + TAIL_S) / dt) + 1

    kgrid = kWaveGrid([nz, nx], [dx, dx])
    kgrid.setTime(nt, dt)
    medium = kWaveMedium(sound_speed=c, density=DENSITY)
    source = kSource()
    source.p0 = _disc_coverage(z0, x0, axial_m, lateral_m, r, dx)
    row = np.flatnonzero(np.abs(x0) <= HALF_APERTURE_M + SENSOR_MARGIN_M)
    mask = np.zeros((nz, nx), dtype=bool)
    mask[0, row] = True
    sensor = kSensor(mask)
    sensor.record = ["p"]
    t = time.perf_counter()
    res = kspaceFirstOrder(
        kgrid, medium, source, sensor, pml_size=PML, pml_alpha=2.0, pml_inside=False,
        smooth_p0=True, backend="python", device="cpu", dtype=np.float32, quiet=True,
    )
    elapsed = time.perf_counter() - t
    p_row = np.asarray(res["p"], dtype=np.float64)          # (row points, nt), C order = ascending x
    traces = _element_weights(x0[row], dx) @ p_row
    info = {"nz": nz, "nx": nx, "nt": nt, "dt_s": dt, "cfl": c * dt / dx, "seconds": elapsed}
    return traces, info


def to_samples(traces: np.ndarray, m: int, shift_s: float = 0.0) -> np.ndarray:
    """Fine-rate traces -> (N_SAMPLES, elements) at FS_HZ: taper, impulse response, delay, decimate."""
    nt = traces.shape[1]
    fine_fs = m * FS_HZ
    taper_n = min(nt // 4, round(2e-6 * fine_fs))
    x = traces.copy()
    if taper_n > 0:
        x[:, -taper_n:] *= 0.5 * (1 + np.cos(np.pi * (np.arange(taper_n) + 1) / taper_n))
    shift_n = shift_s * fine_fs
    ir_n = math.ceil(6 * IR_SIGMA_S * fine_fs)
    n_fft = _fast_len(max(nt + math.ceil(shift_n) + ir_n, N_SAMPLES * m + ir_n))
    f = np.fft.rfftfreq(n_fft, 1 / fine_fs)
    # Gaussian-windowed cosine, zero phase (centred, as the analytic model's templates), peak gain 1.
    k = -2 * (np.pi * IR_SIGMA_S) ** 2
    h = np.exp(k * (f - F0_HZ) ** 2) + np.exp(k * (f + F0_HZ) ** 2)
    h = h * np.exp(-2j * np.pi * f * shift_s)
    y = np.fft.irfft(np.fft.rfft(x, n_fft, axis=1) * h[None, :], n_fft, axis=1)
    return y[:, : N_SAMPLES * m : m].T.copy()


def calibration(out: Path, dx: float, log) -> dict[str, list[float]]:
    """Peak |signal| (before scaling) of a unit disc at 40 mm on axis, per diameter, at CAL_C."""
    path = out / "calibration.json"
    if path.is_file():
        cal = json.loads(path.read_text())
        if cal.get("dx_m") == dx and cal.get("kwave") == KWAVE_VERSION:
            return cal
    m = choose_m(CAL_C, dx)
    peaks = []
    for d_mm in CAL_D_MM:
        traces, info = simulate_disc(0.0, REFERENCE_DISTANCE_M, d_mm * 1e-3, CAL_C, dx, m)
        frame = to_samples(traces, m)
        peaks.append(float(np.abs(frame[:, 31:33]).max()))
        log(f"calibration d={d_mm:.2f} mm: peak {peaks[-1]:.5g}, grid {info['nz']}x{info['nx']}+2*{PML} PML, "
            f"nt {info['nt']}, dt {info['dt_s'] * 1e9:.2f} ns, CFL {info['cfl']:.3f}, {info['seconds']:.1f} s")
    cal = {"dx_m": dx, "kwave": KWAVE_VERSION, "c_m_s": CAL_C,
           "tau_s": [d * 1e-3 / CAL_C for d in CAL_D_MM], "peak": peaks}
    path.write_text(json.dumps(cal, indent=2) + "\n")
    return cal


def counts_scale(cal: dict, diameter_m: float, c: float) -> float:
    """Counts per unit simulated pressure for a disc of (d, c): 2000 / its 40 mm on-axis peak.

    The peak depends on d / c (pulse length against the impulse response, interpolated from the
    calibration) and, in 2-D, on sqrt(d / R): at a fixed d / c, sqrt(c / CAL_C) relative to the
    calibration disc.
    """
    peak = float(np.interp(diameter_m / c, cal["tau_s"], cal["peak"])) * math.sqrt(c / cal["c_m_s"])
    return ADC_COUNTS_PER_UNIT / peak


def choose_m(c: float, dx: float) -> int:
    return math.ceil(c / (CFL_MAX * dx * FS_HZ))


def draw_scene(rng: np.random.Generator, medium_m_s: float | None = None) -> dict:
    """The brief's ranges: c 1440..1638 step 6 (or `medium_m_s`), lateral -30..30 mm, axial 20..60 mm,
    50 % artifacts."""
    c = 1440.0 + 6.0 * float(rng.integers(0, 34))
    if medium_m_s is not None:
        c = medium_m_s
    lateral = (-300 + float(rng.integers(0, 601))) * 0.1e-3
    axial = (100 + float(rng.integers(0, 201))) * 0.2e-3
    scene = {
        "c": c, "lateral": lateral, "axial": axial,
        "diameter": float(rng.uniform(0.9, 2.1)) * 1e-3, "amplitude": float(rng.uniform(0.7, 1.1)),
        "snr_db": float(rng.uniform(-5.0, 2.0)), "artifact": None,
    }
    if rng.integers(0, 2):
        amp = float(rng.uniform(0.01, 0.5))
        distance = float(rng.uniform(1e-3, 15e-3))
        angle = float(rng.uniform(0, 2 * np.pi))
        ref_lat, ref_ax = lateral + distance * math.cos(angle), max(axial + distance * math.sin(angle), 5e-3)
        shift = math.hypot(ref_lat - lateral, ref_ax - axial)
        scene["artifact"] = {"lateral": ref_lat, "axial": ref_ax, "shift": shift, "amplitude": amp}
    return scene


def write_dataset(
    ds: Path, out: Path, seed: int, scenes: list[dict], frames: list[np.ndarray], clean: list[np.ndarray],
    assumed_m_s: float = 1540.0,
) -> None:
    ds.mkdir(parents=True, exist_ok=True)
    rows = []
    for f, s in enumerate(scenes):
        rows.append((f, 0, s["lateral"], s["axial"], s["amplitude"], s["diameter"]))
        a = s["artifact"]
        if a is not None:
            rows.append((f, 1, a["lateral"], a["axial"] + a["shift"], a["amplitude"], s["diameter"]))
    table = np.array(rows, dtype=np.float64).reshape(-1, 6)
    shard = {
        "channel_data": np.stack(frames).astype(np.int16),
        "fs_hz": np.float64(FS_HZ),
        "element_pitch_m": np.float64(PITCH_M),
        "sound_speed_m_s": np.array([s["c"] for s in scenes], dtype=np.float64),   # the medium's: a label
        "assumed_sound_speed_m_s": np.full(len(scenes), assumed_m_s),             # the header a detector gets
        "t0_s": np.zeros(len(scenes)),
        "snr_db": np.array([s["snr_db"] for s in scenes], dtype=np.float64),
        "label_frame": table[:, 0].astype(np.int32),
        "label_class": table[:, 1].astype(np.int8),
        "label_lateral_m": table[:, 2].copy(),
        "label_axial_m": table[:, 3].copy(),
        "label_amplitude": table[:, 4].copy(),
        "label_diameter_m": table[:, 5].copy(),
    }
    tmp = ds / "shard-00000.npz.tmp"
    with tmp.open("wb") as fh:
        np.savez(fh, **shard)
    tmp.replace(ds / "shard-00000.npz")
    manifest = {
        "format": "hil-pa-dataset-v1", "variant": "kwave", "seed": seed, "frames": len(scenes),
        "shard_frames": len(scenes), "shards": ["shard-00000.npz"], "geometry": GEOMETRY,
        "assumed_sound_speed_m_s": assumed_m_s,
        "simulator": f"k-wave-python {KWAVE_VERSION}, python backend (kspaceFirstOrder), 2-D",
    }
    (ds / "manifest.json.tmp").write_text(json.dumps(manifest, indent=2) + "\n")
    (ds / "manifest.json.tmp").replace(ds / "manifest.json")
    tmp = out / "noiseless.npz.tmp"
    with tmp.open("wb") as fh:
        np.savez(fh, channel_data=np.stack(clean).astype(np.float32), scenes=json.dumps(scenes))
    tmp.replace(out / "noiseless.npz")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the dataset, the noiseless frames and the log")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--dx-mm", type=float, default=0.15)
    ap.add_argument("--medium", type=float, default=None,
                    help="the medium's speed of sound for every frame, m/s (default: drawn per frame, 1440-1638)")
    ap.add_argument("--assumed-sound-speed", type=float, default=1540.0,
                    help="the speed written into the frames' headers, m/s: what a Vantage sequence assumes")
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    dx = args.dx_mm * 1e-3
    logf = (out / "log.txt").open("a")

    def log(msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        logf.write(line + "\n")
        logf.flush()

    log(f"k-wave-python {KWAVE_VERSION}, dx {args.dx_mm} mm, {c_ppw(dx)}, frames {args.frames}, seed {args.seed}")
    cal = calibration(out, dx, log)
    rng = np.random.default_rng(args.seed)
    lo, hi = -(1 << (ADC_BITS - 1)), (1 << (ADC_BITS - 1)) - 1
    scenes, frames, clean = [], [], []
    for f in range(args.frames):
        s = draw_scene(rng, args.medium)
        m = choose_m(s["c"], dx)
        scale = counts_scale(cal, s["diameter"], s["c"])
        traces, info = simulate_disc(s["lateral"], s["axial"], s["diameter"], s["c"], dx, m)
        log(f"frame {f} source ({s['lateral'] * 1e3:.1f}, {s['axial'] * 1e3:.1f}) mm "
            f"d {s['diameter'] * 1e3:.2f} c {s['c']:.0f}: "
            f"grid {info['nz']}x{info['nx']} nt {info['nt']} CFL {info['cfl']:.3f} {info['seconds']:.1f} s")
        signal = to_samples(traces, m) * (scale * s["amplitude"])
        a = s["artifact"]
        if a is not None:
            traces, info = simulate_disc(a["lateral"], a["axial"], s["diameter"], s["c"], dx, m)
            log(f"frame {f} artifact reflector ({a['lateral'] * 1e3:.1f}, {a['axial'] * 1e3:.1f}) mm "
                f"shift {a['shift'] * 1e3:.1f} mm: "
                f"grid {info['nz']}x{info['nx']} nt {info['nt']} {info['seconds']:.1f} s")
            signal += to_samples(traces, m, a["shift"] / s["c"]) * (scale * a["amplitude"])
        std = math.sqrt(float(np.mean(signal**2))) / 10 ** (s["snr_db"] / 20)
        noisy = signal + rng.standard_normal(signal.shape) * std
        frames.append(np.clip(np.rint(noisy), lo, hi).astype(np.int16))
        clean.append(signal.astype(np.float32))
        scenes.append(s)
        write_dataset(out / "ds", out, args.seed, scenes, frames, clean, args.assumed_sound_speed)
    log(f"done: {len(scenes)} frames")
    return 0


def c_ppw(dx: float) -> str:
    return f"points per wavelength at 4 MHz: {1440 / 4e6 / dx:.2f} (1440 m/s) .. {1640 / 4e6 / dx:.2f} (1640 m/s)"


if __name__ == "__main__":
    sys.exit(main())
