"""Vibration features (log power spectral density of 1 s windows) and synthetic wheel vibration per terrain.

The multi-sensor paper classifies terrain from the rover's vibration (an accelerometer on the wheel leg) with
a
linear SVM on the log PSD of 1 s windows. :func:`synthetic_vibration` makes such signals for the embedded
scenes:
wheel-rotation harmonics, terrain-dependent impacts (rate and amplitude) exciting a damped structural
resonance,
and low-frequency sinkage noise, with a random speed gain per window, all seeded.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter, welch

from ..errors import InputError


def vibration_windows(signal: np.ndarray, *, rate: float, seconds: float = 1.0) -> np.ndarray:
    """Cut a 1-D signal into non-overlapping windows of ``seconds`` (the tail is dropped)."""
    s = np.asarray(signal, dtype=np.float64).ravel()
    n = int(round(rate * seconds))
    if n < 8:
        raise InputError(f"a {seconds} s window at {rate} Hz holds fewer than 8 samples; raise the rate")
    k = s.size // n
    if k == 0:
        raise InputError(f"signal of {s.size} samples is shorter than one {seconds} s window at {rate} Hz")
    return s[: k * n].reshape(k, n)


def log_psd(windows: np.ndarray, *, rate: float, nperseg: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Welch log10 power spectral density of each window.

    Parameters
    ----------
    windows : (n, samples) array
    rate : float
        Sampling rate in Hz.
    nperseg : int
        Welch segment length (``nperseg // 2 + 1`` frequency bins).

    Returns
    -------
    freqs : (f,) array
    features : (n, f) array of ``log10(PSD + 1e-12)``
    """
    w = np.asarray(windows, dtype=np.float64)
    if w.ndim != 2:
        raise InputError(f"vibration windows must be (n, samples), got shape {w.shape}")
    f, p = welch(w, fs=rate, nperseg=min(nperseg, w.shape[1]), axis=1)
    return f, np.log10(p + 1e-12)


#: Terrain vibration models: impacts per second, impact amplitude, sinkage noise amplitude, resonance (Hz).
TERRAIN_VIBRATION = {
    "rock": (6.0, 0.8, 0.25, 40.0),
    "mixed": (4.0, 0.6, 0.28, 37.0),
    "sand": (2.0, 0.45, 0.32, 34.0),
}


def synthetic_vibration(
    terrain: str, *, n_windows: int, rate: float = 400.0, rng: np.random.Generator, model: dict | None = None
) -> np.ndarray:
    """Synthetic 1 s vibration windows for a terrain.

    Parameters
    ----------
    terrain : str
        A key of ``model`` (default :data:`TERRAIN_VIBRATION`: rock, mixed, sand).
    n_windows : int
    rate : float
        Sampling rate (Hz).
    rng : numpy Generator
    model : dict, optional
        ``{terrain: (impacts per s, impact amplitude, sinkage noise, resonance Hz)}``.

    Returns
    -------
    (n_windows, rate) array
    """
    table = model or TERRAIN_VIBRATION
    if terrain not in table:
        raise InputError(f"no vibration model for terrain '{terrain}'; known: {', '.join(table)}")
    lam, amp, sink, f_res = table[terrain]
    n = int(rate)
    t = np.arange(n) / rate
    out = np.empty((n_windows, n))
    r = np.exp(-2 * np.pi * 6.0 / rate)  # resonance damping
    th = 2 * np.pi * f_res / rate
    b, a = [1.0], [1.0, -2 * r * np.cos(th), r * r]
    for i in range(n_windows):
        gain = rng.uniform(0.5, 1.5)  # speed and load vary from window to window
        imp = np.zeros(n)
        k = rng.poisson(lam * gain)
        if k:
            imp[rng.integers(0, n, k)] = amp * gain * rng.uniform(0.5, 1.5, k)
        ring = lfilter(b, a, imp)
        low = lfilter([0.1], [1.0, -0.9], rng.normal(0.0, sink, n))  # low-pass sinkage / slip noise
        wheel = 0.2 * gain * np.sin(2 * np.pi * 2.5 * gain * t + rng.uniform(0, 2 * np.pi))
        out[i] = ring + low + wheel + rng.normal(0.0, 0.05, n)
    return out
