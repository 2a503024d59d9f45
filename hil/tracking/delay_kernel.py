"""The beamformer's inner loop, compiled: each element's baseband at a fractional delay, carrier restored.

Why compiled: every coherent image, arrival-time reading and waveform subtraction of the detectors
(`coherent.py`) comes down to this loop over (points x elements). In numpy it was a dozen passes
over the arrays (truncate, fraction, two gathers, the interpolation, the phase lookup and its
product), each with its own temporary, and a few of those per network peak were a fifth of the
learned detector's time after its network. One pass in numba does the same float32 arithmetic
without the temporaries. Compiled once per machine (`cache=True` keeps it beside this module;
`sound_speed.compile_loops` does it before a run connects).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numba
import numpy as np
import numpy.typing as npt
from numba import types
from numba.extending import intrinsic

__all__ = ["PHASE_TABLE", "check_baseband", "delayed_baseband", "delayed_loop"]

# one carrier turn in 4096 steps (0.09 degree): the phase of a delay is looked up, not computed
PHASE_TABLE = np.exp(1j * (2 * np.pi * np.arange(4096) / 4096)).astype(np.complex64)
PHASE_TABLE.setflags(write=False)


@intrinsic
def _fma_intrinsic(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """a * b + c rounded once, in float32: the instruction numpy's complex64 multiply is built of.

    Why an intrinsic: numba has no fma, and forming it in float64 (exact product, then rounded)
    made the loop a sixth slower. On a CPU without the instruction LLVM calls the C library's
    `fmaf`, which rounds the same way, only slower.
    """
    signature = types.float32(types.float32, types.float32, types.float32)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return builder.fma(*args)

    return signature, codegen


# the name compiled code calls it by, with the arguments it takes there: (a, b, c)
_fused_multiply_add = cast(Callable[[Any, Any, Any], Any], _fma_intrinsic)


@numba.njit(cache=True, nogil=True)
def delayed_loop(flat: Any, delays: Any, n_samples: int, n_channels: int, element_step: int, phase: Any,
                 turns_per_sample: Any, carrier: bool, out: Any) -> None:
    """`out[p, j]`: `flat` (the baseband's rows, raveled) at delay `delays[p, j]` of element j x `element_step`."""
    mask = phase.shape[0] - 1
    last = n_samples - 1
    for p in range(delays.shape[0]):
        for j in range(delays.shape[1]):
            s = delays[p, j]
            if not (s >= 0 and s < last):          # off the recording (or NaN): the baseband's zero rows
                out[p, j] = 0
                continue
            i0 = np.int32(s)
            frac = s - np.float32(i0)
            idx = i0 * n_channels + j * element_step
            a = flat[idx]
            value = a + (flat[idx + n_channels] - a) * frac
            if carrier:
                turn = phase[np.int32(s * turns_per_sample) & mask]
                # the product as numpy's complex64 multiply forms it, a fused multiply-add per part:
                # numpy's bits (tests/test_compiled_kernels.py)
                vr, vi, tr, ti = value.real, value.imag, turn.real, turn.imag
                value = np.complex64(complex(_fused_multiply_add(vr, tr, -(vi * ti)),
                                             _fused_multiply_add(vr, ti, vi * tr)))
            out[p, j] = value


def check_baseband(iq: npt.NDArray[np.complex64], n_samples: int, n_channels: int) -> None:
    """The compiled loops index `iq` unchecked: a baseband of another frame's shape is refused here."""
    if iq.shape != (n_samples + 2, n_channels):
        raise ValueError(f"baseband of shape {iq.shape} is not the frame's ({n_samples} + 2, {n_channels})")


def delayed_baseband(iq: npt.NDArray[np.complex64], delays_samples: npt.NDArray[np.float32], element_step: int,
                     phase: npt.NDArray[np.complex64], turns_per_sample: float,
                     carrier: bool) -> npt.NDArray[np.complex64]:
    """Per element (the last axis of `delays_samples`, every `element_step`-th of `iq`'s columns), the
    baseband `iq` (samples + 2 zero rows, channels) linearly interpolated at the delay; times the
    carrier's phase at that delay from `phase` (a table of one turn) when `carrier`."""
    n_samples, n_channels = iq.shape[0] - 2, iq.shape[1]
    shape = delays_samples.shape
    delays = np.ascontiguousarray(delays_samples, dtype=np.float32).reshape(-1, shape[-1])
    if element_step < 1 or (shape[-1] - 1) * element_step >= n_channels:
        raise ValueError(f"{shape[-1]} elements every {element_step} do not fit {n_channels} channels")
    out = np.empty(delays.shape, dtype=np.complex64)
    delayed_loop(np.ascontiguousarray(iq).reshape(-1), delays, n_samples, n_channels, element_step, phase,
                  np.float32(turns_per_sample), carrier, out)
    return out.reshape(shape)
