"""The paper's 113 motion descriptors f(xi) (appendix, "Motion descriptors" tables).

They are the targets of the encoder's auxiliary head: 14 descriptors for each of the 7 joints
(98 entries) and 15 whole-trajectory descriptors. The paper's tables name each descriptor and
its formula but leave the preparation of the signals open; every such choice here follows the
authors' public release (`SamratSahoo/DATAFARM`, ``encoder/features.py``, ``fingerprint``), so
that our descriptors are the ones their encoder was trained on (issue 21). Where the release
returns NaN (and imputes the batch's column median afterwards), we return a fixed finite value,
listed below, because a descriptor must not depend on which other crops share its batch.

Naming and order (`DESCRIPTOR_NAMES`): **name-major** -- the 14 per-joint names, each for joints
1..7 (``vel_mean_j1, ..., vel_mean_j7, vel_std_j1, ...``), then the 15 whole-trajectory names.

The paper's table, with the release's preparation (n frames at ``fs`` Hz; duration
``t_n = n / fs``, the release's ``n_raw / rate``; ``eps = 1e-12`` as in the release):

=====================  ==============================================================
descriptor             computation
=====================  ==============================================================
derivatives            v, a, j = D q, D^2 q, D^3 q with D = ``numpy.gradient(x, 1/fs)``
                       (second-order central differences inside, **first-order**
                       one-sided at the two ends: numpy's default ``edge_order=1``).
                       The encoder's inputs use ``edge_order=2``
                       (`datafarm.trajectory.features`); the descriptors are targets only.
vel_* / acc_* / jerk_* mean, population std (ddof 0), max and linear-interpolated 95th
                       percentile of ``|v_j|``, ``|a_j|``, ``|j_j|``
rom                    ``max q_j - min q_j``
vsign                  changes of ``sign(v_j)`` between consecutive frames, a zero velocity
                       counted as positive, divided by ``t_n + eps``
bandfrac_* (per joint  x = v_j minus its mean, times a Hann window (``numpy.hanning(n)``);
and of the speed)      P = ``|rfft(x)|^2`` (no one-sided doubling), the DC bin set to 0;
                       share of P in [0, 0.5), [0.5, 2), [2, 7.5) Hz over P's total. The
                       total includes the Nyquist bin (7.5 Hz at even n), which no band
                       holds, so the three shares can sum to slightly less than 1.
                       Fewer than 8 frames, ``x`` within 1e-8 of 0, or a total below eps:
                       0 in every band (release: NaN).
path_len_per_s         sum of ``|q_{i+1} - q_i|`` over ``t_n + eps``
straightness           ``|q_n - q_1| / (path length + eps)``, so 0 for a motionless crop
speed_*                ``v(t) = |v(t)|_2``: mean, population std, max
frac_moving            share of frames with speed > 0.02 rad/s (strictly)
sparc                  speed zero-padded to ``2^(ceil(log2 n) + 4)``; FFT magnitude over
                       (max + eps), kept up to ``min(10 Hz, fs / 2)``, then from the first
                       to the last bin with amplitude >= 0.05; minus the arc length with
                       frequency normalised by the kept span (Balasubramanian et al. 2015).
                       Fewer than 4 frames, a constant speed (``numpy.allclose(v, v[0])``)
                       or fewer than 2 kept bins: 0 (release: NaN)
ldlj                   ``-log((n / fs)^3 / v_peak^2 * sum(v''^2) / fs)`` with
                       ``v'' = gradient(gradient(v))`` (edge_order 1, as the release), the
                       dimensionless jerk floored at 1e-6 so constant and motionless crops
                       stay finite (13.8; release: NaN below 1e-12 or for v_peak < eps)
submov_per_sec         peaks of the speed (``scipy.signal.find_peaks``, prominence >=
                       0.05 (max v + eps)) over ``t_n + eps``
spec_centroid,         S = ``|rfft(v - mean v)|^2`` (no window), DC bin set to 0, over its
spec_bandwidth,        sum; centroid and bandwidth in Hz; entropy ``-sum S log S / log K``
spec_entropy           with K = n // 2 + 1 bins (0 log 0 = 0). Fewer than 4 frames, a
                       centred speed within 1e-8 of 0 or a total below eps: 0 for all three
                       (release: NaN)
=====================  ==============================================================

The spectral preparation is what separates teleoperation from planner motion (the release's
comment calls it "the main axis"): with the mean removed and the DC dropped, a one-signed reach
no longer puts nearly all its power in the low band whatever its style.

Every descriptor is finite for any finite input of at least 3 frames.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import find_peaks

from datafarm.errors import InputError
from datafarm.rates import F_HZ

NUM_JOINTS = 7
MIN_FRAMES = 3
MOVING_SPEED = 0.02  # rad/s, frac_moving threshold (paper)
SUBMOV_PROMINENCE = 0.05  # fraction of max speed (paper)
# Low, mid and high bands in Hz (paper; the release's BANDS_HZ), fixed whatever fs is.
BANDS_HZ: tuple[tuple[float, float], ...] = ((0.0, 0.5), (0.5, 2.0), (2.0, 7.5))
EPS = 1e-12  # the release's _EPS: guards the divisions by durations, lengths and totals
# numpy.allclose(x, 0)'s tolerance, with which the release calls a centred signal empty.
ZERO_ATOL = 1e-8
MIN_BAND_FRAMES = 8  # the release's band fractions need 8 frames, its speed spectrum and SPARC 4
MIN_SPECTRUM_FRAMES = 4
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
    if L < MIN_SPECTRUM_FRAMES:
        return np.zeros(n)
    nfft = 1 << (math.ceil(math.log2(L)) + padlevel)
    kc = math.floor(min(fc, fs / 2) * nfft / fs + 1e-9)  # last bin at or below the cut-off
    out = np.empty(n)
    chunk = max(1, _FFT_CHUNK_ELEMENTS // nfft)
    for s in range(0, n, chunk):
        mag = np.abs(np.fft.rfft(v[s : s + chunk], nfft, axis=1))  # (c, nfft // 2 + 1)
        peak = mag.max(axis=1, keepdims=True)  # (c, 1)
        mag = mag[:, : kc + 1] / (peak + EPS)  # (c, kc + 1)
        above = mag >= amp_th
        first = np.argmax(above, axis=1)  # (c,)
        last = kc - np.argmax(above[:, ::-1], axis=1)
        span = np.maximum(last - first, 1)[:, None] * (fs / nfft)  # Hz; frequency normalised by it
        seg = np.arange(kc)[None, :]
        inside = (seg >= first[:, None]) & (seg < last[:, None])  # (c, kc)
        arc = np.sqrt(((fs / nfft) / (span + EPS)) ** 2 + np.diff(mag, axis=1) ** 2)
        inside &= above.any(axis=1, keepdims=True)  # a zero profile has no spectrum to measure
        out[s : s + len(mag)] = -(arc * inside).sum(axis=1)
    # numpy.allclose(v, v[0]): the release gives a constant speed no SPARC (NaN); we give 0.
    constant = (np.abs(v - v[:, :1]) <= ZERO_ATOL + 1e-5 * np.abs(v[:, :1])).all(axis=1)
    return np.where(constant, 0.0, out)


def sparc(speed: np.ndarray, fs: float, padlevel: int = 4, fc: float = 10.0, amp_th: float = 0.05) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015); closer to 0 is smoother.

    The profile (L,) is zero-padded to ``2^(ceil(log2 L) + padlevel)`` samples; the magnitude
    of its FFT is normalised by its maximum and kept up to ``min(fc, fs / 2)`` Hz, then from the
    first to the last frequency whose amplitude is >= ``amp_th``. SPARC is minus the arc length
    of that curve with frequency normalised by the kept frequency span. A profile of fewer than
    4 samples, a constant one, or one whose kept spectrum is a single bin gives 0.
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
    jerk = np.gradient(np.gradient(v, dt, axis=1), dt, axis=1)  # (n, L): v'' as the release takes it
    integral = (jerk**2).sum(axis=1) * dt
    moving = v_peak >= EPS
    dj = np.where(moving, duration**3 / np.where(moving, v_peak, 1.0) ** 2 * integral, 0.0)
    return -np.log(np.maximum(dj, DJ_FLOOR))


def ldlj(speed: np.ndarray, fs: float) -> float:
    """Log dimensionless jerk of a speed profile (Balasubramanian et al. 2015); higher is smoother.

    ``-log((T^3 / v_peak^2) * sum(v''^2) dt)`` with ``T = L / fs`` and ``v''`` numpy's
    gradient applied twice (central inside, first order at the ends), both as in the DATAFARM
    release's ``ldlj_speed``; the dimensionless jerk is floored at 1e-6 so that a constant or
    zero speed gives a finite value (13.8).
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


def _centred_spectrum(x: np.ndarray, window: bool) -> np.ndarray:
    """Power |rfft|^2 along axis 1 of x (n, L, ...) minus its mean -> (n, L // 2 + 1, ...), DC 0.

    With ``window`` the centred signal is multiplied by ``numpy.hanning(L)`` first (the
    release's band fractions); the speed spectrum's shape is taken without one.
    """
    L = x.shape[1]
    centred = x - x.mean(axis=1, keepdims=True)
    if window:
        centred = centred * np.hanning(L).reshape((1, -1) + (1,) * (x.ndim - 2))
    P = np.abs(np.fft.rfft(centred, axis=1)) ** 2
    P[:, 0] = 0.0  # the DC bin is dropped from the bands and from the total
    return P


def _has_spectrum(x: np.ndarray, P: np.ndarray, min_frames: int) -> np.ndarray:
    """Rows of x (n, L, ...) whose centred power P has something to share out -> (n, ...) bool."""
    centred = x - x.mean(axis=1, keepdims=True)
    nonzero = (np.abs(centred) > ZERO_ATOL).any(axis=1)
    return nonzero & (P.sum(axis=1) >= EPS) & (x.shape[1] >= min_frames)


def _band_fractions(x: np.ndarray, fs: float) -> np.ndarray:
    """Shares of x's (n, L, ...) Hann-windowed AC power in the low, mid, high bands -> (n, 3, ...)."""
    P = _centred_spectrum(x, window=True)
    freqs = np.fft.rfftfreq(x.shape[1], 1.0 / fs).reshape((1, -1) + (1,) * (x.ndim - 2))
    total = P.sum(axis=1)
    ok = _has_spectrum(x, P, MIN_BAND_FRAMES)
    safe = np.where(ok, total, 1.0)
    shares = [
        np.where(ok, (P * ((freqs >= lo) & (freqs < hi))).sum(axis=1) / safe, 0.0) for lo, hi in BANDS_HZ
    ]
    return np.stack(shares, axis=1)


def _spectral_shape(speed: np.ndarray, fs: float) -> np.ndarray:
    """Centroid, bandwidth, entropy and 3 band fractions of the speed spectrum (n, L) -> (n, 6)."""
    P = _centred_spectrum(speed, window=False)  # (n, K)
    ok = _has_spectrum(speed, P, MIN_SPECTRUM_FRAMES)
    total = P.sum(axis=1, keepdims=True)
    S = np.where(ok[:, None], P / np.where(ok[:, None], total, 1.0), 0.0)  # rows without power stay 0
    nu = np.fft.rfftfreq(speed.shape[1], 1.0 / fs)
    centroid = (S * nu).sum(axis=1)
    bandwidth = np.sqrt((S * (nu - centroid[:, None]) ** 2).sum(axis=1))
    plogp = np.where(S > 0, S * np.log(np.where(S > 0, S, 1.0)), 0.0)
    entropy = -plogp.sum(axis=1) / math.log(P.shape[1])
    return np.column_stack([centroid, bandwidth, entropy, _band_fractions(speed, fs)])


# --------------------------------------------------------------------------- per joint


def _sign_changes(v: np.ndarray) -> np.ndarray:
    """Sign changes along axis 1 of v (n, L, 7), a zero counted as positive -> (n, 7)."""
    s = np.where(v < 0, -1.0, 1.0)
    return (s[:, 1:] != s[:, :-1]).sum(axis=1)


def _per_joint(q: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, fs: float) -> np.ndarray:
    """The 14 per-joint descriptors of q, v, a, j (n, L, 7) -> (n, 14, 7)."""
    t_n = q.shape[1] / fs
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
        _sign_changes(v) / (t_n + EPS),
    ]
    bands = _band_fractions(v, fs)  # (n, 3, 7)
    return np.concatenate([np.stack(rows, axis=1), bands], axis=1)


# --------------------------------------------------------------------------- whole trajectory


def _path_geometry(q: np.ndarray, fs: float) -> np.ndarray:
    """Path length per second and straightness of q (n, L, 7) -> (n, 2)."""
    t_n = q.shape[1] / fs
    length = np.linalg.norm(np.diff(q, axis=1), axis=2).sum(axis=1)  # (n,)
    chord = np.linalg.norm(q[:, -1] - q[:, 0], axis=1)
    return np.column_stack([length / (t_n + EPS), chord / (length + EPS)])


def _submovements_per_s(speed: np.ndarray, fs: float) -> np.ndarray:
    """Prominent speed peaks per second, rows of speed (n, L) -> (n,).

    A per-row loop: scipy's prominence search is compiled and cheap next to the FFTs.
    """
    t_n = speed.shape[1] / fs
    counts = np.zeros(speed.shape[0])
    for i, row in enumerate(speed):
        counts[i] = len(find_peaks(row, prominence=SUBMOV_PROMINENCE * (row.max() + EPS))[0])
    return counts / (t_n + EPS)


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
    h = 1.0 / fs
    v = np.gradient(q, h, axis=1)  # (n, L, 7); numpy's default edge_order=1, as the release
    a = np.gradient(v, h, axis=1)
    j = np.gradient(a, h, axis=1)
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
