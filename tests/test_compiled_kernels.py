"""The compiled loops (numba) against plain numpy statements of the same arithmetic.

The beamformer's delay loop must give numpy's bits (its docstring says so, and every detector's
figures rest on it); the speed fit's small solvers must agree with numpy's to float rounding.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from hil.tracking.delay_kernel import PHASE_TABLE, check_baseband, delayed_baseband
from hil.tracking.sound_speed import _biweight, _solve3, _weighted_median


def _numpy_delayed(iq: npt.NDArray[np.complex64], s: npt.NDArray[np.float32], element_step: int,
                   turns_per_sample: float, carrier: bool) -> npt.NDArray[np.complex64]:
    """The loop in numpy: floor, fraction, two gathers, linear interpolation, the carrier's phase from the table."""
    n_s, n_ch = iq.shape[0] - 2, iq.shape[1]
    with np.errstate(invalid="ignore"):                         # NaN's integer part is set aside below
        i0 = s.astype(np.int32)
    frac = s - i0.astype(np.float32)
    outside = ~((s >= 0) & (s < n_s - 1))
    i0[outside] = n_s                                          # off the recording (or NaN): the zero rows
    frac[outside] = 0                                          # (a NaN delay gives 0, not NaN)
    idx = i0 * n_ch + np.arange(0, n_ch, element_step, dtype=np.int32)
    flat = iq.reshape(-1)
    a = np.take(flat, idx)
    b = np.take(flat, idx + n_ch) - a
    b *= frac
    a += b
    if carrier:
        with np.errstate(invalid="ignore"):
            k = (s * np.float32(turns_per_sample)).astype(np.int32) & (len(PHASE_TABLE) - 1)
        a *= np.take(PHASE_TABLE, k)
    return a


@pytest.mark.parametrize("element_step", [1, 3, 4])
@pytest.mark.parametrize("carrier", [True, False])
def test_the_delay_loop_gives_numpys_bits(element_step: int, carrier: bool) -> None:
    rng = np.random.default_rng(3)
    n_s, n_ch = 1024, 64
    iq = (rng.standard_normal((n_s + 2, n_ch)) + 1j * rng.standard_normal((n_s + 2, n_ch))).astype(np.complex64) * 300
    iq[n_s:] = 0
    n_el = len(range(0, n_ch, element_step))                  # as `xe[::element_step]` has
    s = rng.uniform(-40.0, n_s + 40.0, (37, 5, n_el)).astype(np.float32)
    s[0, 0, :3] = [np.nan, n_s - 1.0, n_s - 1.5]                # NaN, the last sample, just inside it
    got = delayed_baseband(iq, s, element_step, PHASE_TABLE, 26.0 / n_s * len(PHASE_TABLE), carrier)
    want = _numpy_delayed(iq, s, element_step, 26.0 / n_s * len(PHASE_TABLE), carrier)
    assert got.shape == s.shape and got.dtype == np.complex64
    assert np.array_equal(got, want)
    assert got[0, 0, 0] == 0 and got[0, 0, 1] == 0 and got[0, 0, 2] != 0


def test_the_delay_loop_refuses_more_elements_than_the_baseband_has() -> None:
    iq = np.zeros((10, 8), dtype=np.complex64)
    delayed_baseband(iq, np.zeros((3, 3), dtype=np.float32), 3, PHASE_TABLE, 1.0, True)   # channels 0, 3, 6
    with pytest.raises(ValueError, match="do not fit 8 channels"):
        delayed_baseband(iq, np.zeros((3, 3), dtype=np.float32), 4, PHASE_TABLE, 1.0, True)
    with pytest.raises(ValueError, match="is not the frame's"):
        check_baseband(iq, 10, 8)


def test_the_3x3_solver_agrees_with_numpy_and_refuses_a_singular_system() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        m = rng.standard_normal((3, 3)) * rng.uniform(0.01, 100.0)
        v = rng.standard_normal(3)
        ok, x = _solve3(m, v)
        assert ok and np.allclose(x, np.linalg.solve(m, v), rtol=1e-9, atol=1e-12)
    ok, _ = _solve3(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]), np.ones(3))
    assert not ok


def test_the_biweight_weighs_about_the_weighted_median() -> None:
    rng = np.random.default_rng(7)
    residual = rng.normal(0.0, 1e-9, 64)
    residual[:6] = 40e-9                                      # six elements a reflection bent
    w = rng.uniform(0.2, 1.0, 64)
    order = np.argsort(residual)
    cum = np.cumsum(w[order])
    assert _weighted_median(residual, w) == residual[order][np.searchsorted(cum, cum[-1] / 2)]
    weights = _biweight(residual, w, 4.685)
    assert np.all(weights[:6] == 0.0)                        # the outliers count for nothing
    assert np.all(weights[6:] > 0.5) and np.all(weights <= 1.0)


def test_making_a_detector_compiles_the_loops_before_any_frame() -> None:
    """A run builds its detector before it connects; the first pulse must not wait for numba."""
    import subprocess
    import sys

    code = ("from hil.tracking.registry import make_detector\n"
            "from hil.tracking.delay_kernel import delayed_loop\n"
            "from hil.tracking.sound_speed import _fit_loop\n"
            "assert not delayed_loop.signatures and not _fit_loop.signatures\n"
            "make_detector('das')\n"
            "assert delayed_loop.signatures and _fit_loop.signatures, 'not compiled'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
