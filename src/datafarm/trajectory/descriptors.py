"""The paper's 113 motion descriptors f(xi) (appendix, "Motion descriptors" tables).

They are the targets of the encoder's auxiliary head: 14 descriptors for each of the 7 joints
(98 entries) and 15 whole-trajectory descriptors. All are computed from configurations sampled
uniformly at ``fs`` (F = 15 Hz), with v, a, j = D q, D^2 q, D^3 q by the central differences of
`datafarm.trajectory.features` (as ``numpy.gradient`` with ``edge_order=2``: second order,
one-sided at the ends).

Naming and order (`DESCRIPTOR_NAMES`): **name-major** -- the 14 per-joint names, each for joints
1..7 (``vel_mean_j1, ..., vel_mean_j7, vel_std_j1, ...``), then the 15 whole-trajectory names.

Definitions where the paper's table leaves a choice (n frames, duration ``t_n = (n - 1) / fs``,
i.e. the time of the last frame with ``t_1 = 0``):

- ``*_std``: population standard deviation (ddof = 0); ``vel_p95``: linear-interpolated
  95th percentile (``numpy.percentile``).
- ``vsign``: number of sign changes of ``v_j`` between consecutive frames, zeros skipped (a
  ``+, 0, -`` run counts once), divided by ``t_n``: reversals per second. Velocities within
  1e-9 rad/s of 0 count as 0: that is rounding noise of the differences, not motion.
- Power spectra: one-sided ``|rfft(x)|^2`` of the n samples, no window, no detrending, no
  padding, with the bins other than DC and Nyquist doubled so the total equals the signal's
  energy (Parseval). Bin k is at ``k fs / n`` Hz; ``N_freq = n // 2 + 1`` bins.
- Band fractions: power in low [0, 0.5) Hz, mid [0.5, 2) Hz and high [2, fs/2] Hz (the high
  band is closed at Nyquist, 7.5 Hz at F = 15, so the three fractions sum to 1), over the total.
  The DC bin belongs to the low band. A signal with zero power gets 0 in every band.
- ``S(nu)``: the speed's one-sided power spectrum divided by its sum. ``spec_centroid`` and
  ``spec_bandwidth`` in Hz; ``spec_entropy`` = ``-sum S log S / log N_freq`` in [0, 1]
  (0 log 0 = 0). Zero power gives 0 for all three.
- ``straightness`` = ``|q_n - q_1| / path length``, 1.0 for a path of zero length.
- ``frac_moving``: fraction of frames with speed > 0.02 rad/s (strictly).
- ``submov_per_sec``: peaks of the speed found by ``scipy.signal.find_peaks`` with prominence
  >= 0.05 max v (interior local maxima only; none when v == 0), divided by ``t_n``.
- ``sparc`` and ``ldlj``: `sparc` and `ldlj` below applied to the speed, SPARC's 10 Hz cut-off
  limited to ``fs / 2``. LDLJ follows the authors' code (which reproduces their published
  reference value): duration ``n / fs`` rather than the table's ``t_n``, and ``v''`` by the
  three-point second difference; the dimensionless jerk is floored at 1e-6 (LDLJ <= 13.8) so
  constant-speed and motionless crops stay finite. A motionless crop has SPARC 0.
- Every descriptor is finite for any finite input of at least 3 frames.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.signal import find_peaks

from datafarm.errors import InputError
from datafarm.trajectory.features import F_HZ, gradient_np

NUM_JOINTS = 7
MIN_FRAMES = 3
MOVING_SPEED = 0.02  # rad/s, frac_moving threshold (paper)
VSIGN_ZERO = 1e-9  # rad/s, |v| at or below this has no sign
SUBMOV_PROMINENCE = 0.05  # fraction of max speed (paper)
BAND_EDGES_HZ = (0.5, 2.0)  # low | mid | high boundaries (paper)
# Floor of the dimensionless jerk: a constant-speed profile has zero jerk and would give
# LDLJ = +inf; the floor caps LDLJ at -log(1e-6) = 13.8 (real movements lie far below, ~ -5..-30).
DJ_FLOOR = 1e-6
# Rows per FFT chunk scale inversely with the FFT length, to bound memory (~ 64 MB complex128).
_FFT_CHUNK_ELEMENTS = 1 << 22

PER_JOINT_NAMES: tuple[str, ...] = (
    "vel_mean",
    "vel_std",
    "vel_max",
    "vel_p95",
    "acc_mean",
    "acc_std",
    "acc_max",
    "jerk_mean",
    "jerk_max",
    "rom",
    "vsign",
    "bandfrac_low",
    "bandfrac_mid",
    "bandfrac_high",
)
WHOLE_NAMES: tuple[str, ...] = (
    "path_len_per_s",
    "straightness",
    "speed_mean",
    "speed_std",
    "speed_max",
    "frac_moving",
    "sparc",
    "ldlj",
    "submov_per_sec",
    "spec_centroid",
    "spec_bandwidth",
    "spec_entropy",
    "bandfrac_low_speed",
    "bandfrac_mid_speed",
    "bandfrac_high_speed",
)


def _joint_names(*names: str) -> tuple[str, ...]:
    return tuple(f"{n}_j{k}" for n in names for k in range(1, NUM_JOINTS + 1))


DESCRIPTOR_NAMES: tuple[str, ...] = _joint_names(*PER_JOINT_NAMES) + WHOLE_NAMES
DESCRIPTOR_GROUPS: dict[str, tuple[str, ...]] = {
    "velocity": _joint_names("vel_mean", "vel_std", "vel_max", "vel_p95"),
    "acceleration_jerk": _joint_names("acc_mean", "acc_std", "acc_max", "jerk_mean", "jerk_max"),
    "extent_reversals": _joint_names("rom", "vsign"),
    "spectral_band": _joint_names("bandfrac_low", "bandfrac_mid", "bandfrac_high"),
    "path_geometry": ("path_len_per_s", "straightness"),
    "speed": ("speed_mean", "speed_std", "speed_max", "frac_moving"),
    "smoothness": ("sparc", "ldlj", "submov_per_sec"),
    "spectral_shape": (
        "spec_centroid",
        "spec_bandwidth",
        "spec_entropy",
        "bandfrac_low_speed",
        "bandfrac_mid_speed",
        "bandfrac_high_speed",
    ),
}
# The band-fraction and spectral descriptors, weighted 4x in the encoder's auxiliary loss.
BAND_AND_SPECTRAL: tuple[str, ...] = DESCRIPTOR_GROUPS["spectral_band"] + DESCRIPTOR_GROUPS["spectral_shape"]
NUM_DESCRIPTORS = len(DESCRIPTOR_NAMES)
assert NUM_DESCRIPTORS == 113
assert sorted(sum(DESCRIPTOR_GROUPS.values(), ())) == sorted(DESCRIPTOR_NAMES)


# --------------------------------------------------------------------------- smoothness


def _sparc_rows(v: np.ndarray, fs: float, padlevel: int, fc: float, amp_th: float) -> np.ndarray:
    """SPARC of each row of v (n, L) -> (n,); see `sparc`."""
    n, L = v.shape
    nfft = 1 << (math.ceil(math.log2(L)) + padlevel)
    kc = math.floor(min(fc, fs / 2) * nfft / fs + 1e-9)  # last bin at or below the cut-off
    out = np.empty(n)
    chunk = max(1, _FFT_CHUNK_ELEMENTS // nfft)
    for s in range(0, n, chunk):
        mag = np.abs(np.fft.rfft(v[s : s + chunk], nfft, axis=1))  # (c, nfft // 2 + 1)
        peak = mag.max(axis=1, keepdims=True)  # (c, 1)
        mag = mag[:, : kc + 1] / np.where(peak > 0, peak, 1.0)  # (c, kc + 1)
        above = mag >= amp_th
        first = np.argmax(above, axis=1)  # (c,)
        last = kc - np.argmax(above[:, ::-1], axis=1)
        span = np.maximum(last - first, 1)[:, None]  # bins; frequency normalised by the span
        seg = np.arange(kc)[None, :]
        inside = (seg >= first[:, None]) & (seg < last[:, None])  # (c, kc)
        arc = np.sqrt((1.0 / span) ** 2 + np.diff(mag, axis=1) ** 2)
        inside &= above.any(axis=1, keepdims=True)  # a zero profile has no spectrum to measure
        out[s : s + len(mag)] = -(arc * inside).sum(axis=1)
    return out


def sparc(speed: np.ndarray, fs: float, padlevel: int = 4, fc: float = 10.0, amp_th: float = 0.05) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015); closer to 0 is smoother.

    The profile (L,) is zero-padded to ``2^(ceil(log2 L) + padlevel)`` samples; the magnitude
    of its FFT is normalised by its maximum and kept up to ``min(fc, fs / 2)`` Hz, then from the
    first to the last frequency whose amplitude is >= ``amp_th``. SPARC is minus the arc length
    of that curve with frequency normalised by the kept frequency span. A zero profile, or one
    whose kept spectrum is a single bin, gives 0.
    """
    v = _as_profile(speed, "speed", 2)
    _check_fs(fs)
    if padlevel < 0 or not fc > 0 or not 0 < amp_th < 1:
        raise InputError(f"need padlevel >= 0, fc > 0, 0 < amp_th < 1; got {padlevel}, {fc}, {amp_th}")
    return float(_sparc_rows(v[None], fs, padlevel, fc, amp_th)[0])


def _ldlj_rows(v: np.ndarray, fs: float) -> np.ndarray:
    """LDLJ of each row of v (n, L) -> (n,); see `ldlj`."""
    dt = 1.0 / fs
    duration = v.shape[1] * dt
    v_peak = np.abs(v).max(axis=1)  # (n,)
    jerk = np.diff(v, 2, axis=1) / dt**2  # (n, L - 2): second derivative of speed
    integral = (jerk**2).sum(axis=1) * dt
    with np.errstate(divide="ignore", invalid="ignore"):
        dj = np.where(v_peak > 0, duration**3 / np.where(v_peak > 0, v_peak, 1.0) ** 2 * integral, 0.0)
    return -np.log(np.maximum(dj, DJ_FLOOR))


def ldlj(speed: np.ndarray, fs: float) -> float:
    """Log dimensionless jerk of a speed profile (Balasubramanian et al. 2015); higher is smoother.

    ``-log((T^3 / v_peak^2) * sum(v''^2) dt)`` with ``T = L / fs`` (the authors' convention),
    ``v''`` the second difference ``(v[i+1] - 2 v[i] + v[i-1]) / dt^2`` (the central second
    derivative, as in the authors' code), and the dimensionless jerk floored at 1e-6 so that a
    constant or zero speed gives a finite value (13.8).
    """
    v = _as_profile(speed, "speed", 3)
    _check_fs(fs)
    return float(_ldlj_rows(v[None], fs)[0])


def _as_profile(x: np.ndarray, name: str, min_len: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < min_len:
        raise InputError(f"{name} must be a 1-D profile of at least {min_len} samples, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError(f"{name} has a non-finite value at index {int(np.argmin(np.isfinite(x)))}")
    return x


# --------------------------------------------------------------------------- spectra


def _power_one_sided(x: np.ndarray) -> np.ndarray:
    """One-sided power spectrum along axis 1 of x (n, L, ...) -> (n, L // 2 + 1, ...)."""
    L = x.shape[1]
    P = np.abs(np.fft.rfft(x, axis=1)) ** 2
    weight = np.full(P.shape[1], 2.0)
    weight[0] = 1.0
    if L % 2 == 0:
        weight[-1] = 1.0  # the Nyquist bin has no mirror image
    return P * weight.reshape((1, -1) + (1,) * (x.ndim - 2))


def _band_fractions(P: np.ndarray, L: int, fs: float) -> np.ndarray:
    """Shares of power (n, K, ...) in the low, mid and high bands -> (n, 3, ...)."""
    freqs = np.arange(P.shape[1]) * fs / L
    edges = (-1.0, *BAND_EDGES_HZ, np.inf)
    total = P.sum(axis=1)
    safe = np.where(total > 0, total, 1.0)
    shares = []
    for lo, hi in itertools.pairwise(edges):
        band = ((freqs >= lo) & (freqs < hi)).reshape((1, -1) + (1,) * (P.ndim - 2))
        shares.append(np.where(total > 0, (P * band).sum(axis=1) / safe, 0.0))
    return np.stack(shares, axis=1)


def _spectral_shape(speed: np.ndarray, fs: float) -> np.ndarray:
    """Centroid, bandwidth, entropy and 3 band fractions of the speed spectrum (n, L) -> (n, 6)."""
    L = speed.shape[1]
    P = _power_one_sided(speed)  # (n, K)
    total = P.sum(axis=1, keepdims=True)
    S = P / np.where(total > 0, total, 1.0)  # zero rows stay zero
    nu = np.arange(P.shape[1]) * fs / L
    centroid = (S * nu).sum(axis=1)
    bandwidth = np.sqrt((S * (nu - centroid[:, None]) ** 2).sum(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        plogp = np.where(S > 0, S * np.log(np.where(S > 0, S, 1.0)), 0.0)
    entropy = -plogp.sum(axis=1) / math.log(P.shape[1])
    return np.column_stack([centroid, bandwidth, entropy, _band_fractions(P, L, fs)])


# --------------------------------------------------------------------------- per joint


def _sign_changes(v: np.ndarray) -> np.ndarray:
    """Sign changes along axis 1 of v (n, L, 7), (near-)zeros skipped -> (n, 7)."""
    s = np.where(np.abs(v) > VSIGN_ZERO, np.sign(v), 0.0)
    L = v.shape[1]
    # Carry the last nonzero sign forward over zeros (leading zeros stay 0).
    idx = np.where(s != 0, np.arange(L)[None, :, None], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    carried = np.where(idx >= 0, np.take_along_axis(s, np.maximum(idx, 0), axis=1), 0.0)
    return (carried[:, 1:] * carried[:, :-1] < 0).sum(axis=1)


def _per_joint(q: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, fs: float) -> np.ndarray:
    """The 14 per-joint descriptors of q, v, a, j (n, L, 7) -> (n, 14, 7)."""
    t_n = (q.shape[1] - 1) / fs
    av, aa, aj = np.abs(v), np.abs(a), np.abs(j)
    rows = [
        av.mean(axis=1),
        av.std(axis=1),
        av.max(axis=1),
        np.percentile(av, 95, axis=1),
        aa.mean(axis=1),
        aa.std(axis=1),
        aa.max(axis=1),
        aj.mean(axis=1),
        aj.max(axis=1),
        q.max(axis=1) - q.min(axis=1),
        _sign_changes(v) / t_n,
    ]
    bands = _band_fractions(_power_one_sided(v), q.shape[1], fs)  # (n, 3, 7)
    return np.concatenate([np.stack(rows, axis=1), bands], axis=1)


# --------------------------------------------------------------------------- whole trajectory


def _path_geometry(q: np.ndarray, fs: float) -> np.ndarray:
    """Path length per second and straightness of q (n, L, 7) -> (n, 2)."""
    t_n = (q.shape[1] - 1) / fs
    length = np.linalg.norm(np.diff(q, axis=1), axis=2).sum(axis=1)  # (n,)
    chord = np.linalg.norm(q[:, -1] - q[:, 0], axis=1)
    straight = np.where(length > 0, chord / np.where(length > 0, length, 1.0), 1.0)
    return np.column_stack([length / t_n, straight])


def _submovements_per_s(speed: np.ndarray, fs: float) -> np.ndarray:
    """Prominent speed peaks per second, rows of speed (n, L) -> (n,).

    A per-row loop: scipy's prominence search is compiled and cheap next to the FFTs.
    """
    t_n = (speed.shape[1] - 1) / fs
    counts = np.zeros(speed.shape[0])
    for i, row in enumerate(speed):
        peak = row.max()
        if peak > 0:
            counts[i] = len(find_peaks(row, prominence=SUBMOV_PROMINENCE * peak)[0])
    return counts / t_n


def _whole(q: np.ndarray, v: np.ndarray, fs: float) -> np.ndarray:
    """The 15 whole-trajectory descriptors of q, v (n, L, 7) -> (n, 15)."""
    speed = np.linalg.norm(v, axis=2)  # (n, L)
    stats = np.column_stack(
        [speed.mean(axis=1), speed.std(axis=1), speed.max(axis=1), (speed > MOVING_SPEED).mean(axis=1)]
    )
    smooth = np.column_stack(
        [_sparc_rows(speed, fs, 4, 10.0, 0.05), _ldlj_rows(speed, fs), _submovements_per_s(speed, fs)]
    )
    return np.column_stack([_path_geometry(q, fs), stats, smooth, _spectral_shape(speed, fs)])


def _descriptors_dense(q: np.ndarray, fs: float) -> np.ndarray:
    """All 113 descriptors of n equal-length sequences q (n, L, 7) -> (n, 113)."""
    v = gradient_np(q, fs)  # (n, L, 7)
    a = gradient_np(v, fs)
    j = gradient_np(a, fs)
    per_joint = _per_joint(q, v, a, j, fs).reshape(q.shape[0], -1)  # name-major (n, 98)
    return np.concatenate([per_joint, _whole(q, v, fs)], axis=1)


# --------------------------------------------------------------------------- public API


def _check_fs(fs: float) -> None:
    if not (math.isfinite(fs) and fs > 0):
        raise InputError(f"fs must be a positive number of Hz, got {fs}")


def descriptors(q: np.ndarray, fs: float = F_HZ) -> dict[str, float]:
    """The 113 motion descriptors of one trajectory q (T, 7) sampled at fs Hz (T >= 3).

    Returns ``{name: value}`` in `DESCRIPTOR_NAMES` order; definitions in the module docstring.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS or q.shape[0] < MIN_FRAMES:
        raise InputError(f"q must have shape (T >= {MIN_FRAMES}, 7), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError(f"q has a non-finite value in frame {int(np.nonzero(~np.isfinite(q))[0][0])}")
    _check_fs(fs)
    values = _descriptors_dense(q[None], fs)[0]
    return dict(zip(DESCRIPTOR_NAMES, values.tolist(), strict=True))


def descriptors_batch(q: np.ndarray, lengths: np.ndarray, fs: float = F_HZ) -> np.ndarray:
    """Descriptors of a padded batch: q (B, T, 7), row b valid on its first ``lengths[b]`` frames.

    Returns (B, 113) in `DESCRIPTOR_NAMES` order, row b equal to ``descriptors(q[b, :lengths[b]])``.
    Rows are grouped by length, so every FFT, percentile and difference sees exactly the
    row's own frames; each group is computed in one vectorised pass.
    """
    q = np.asarray(q, dtype=np.float64)
    lengths = np.asarray(lengths)
    _check_batch(q, lengths)
    _check_fs(fs)
    out = np.empty((q.shape[0], NUM_DESCRIPTORS))
    for L in np.unique(lengths):
        rows = np.nonzero(lengths == L)[0]
        out[rows] = _descriptors_dense(q[rows, :L], fs)
    return out


def _check_batch(q: np.ndarray, lengths: np.ndarray) -> None:
    if q.ndim != 3 or q.shape[2] != NUM_JOINTS:
        raise InputError(f"q must have shape (B, T, 7), got {q.shape}")
    if lengths.shape != (q.shape[0],) or not np.issubdtype(lengths.dtype, np.integer):
        raise InputError(f"lengths must be {q.shape[0]} integers, got {lengths.dtype} {lengths.shape}")
    bad = np.nonzero((lengths < MIN_FRAMES) | (lengths > q.shape[1]))[0]
    if bad.size:
        raise InputError(f"lengths[{bad[0]}] = {lengths[bad[0]]} is outside [{MIN_FRAMES}, {q.shape[1]}]")
    valid = np.arange(q.shape[1])[None, :] < lengths[:, None]  # (B, T)
    finite = np.isfinite(q).all(axis=2) | ~valid
    bad = np.nonzero(~finite.all(axis=1))[0]
    if bad.size:
        raise InputError(f"q row {bad[0]} has a non-finite value within its length")
