"""The 113 motion descriptors: names, SPARC/LDLJ reference values, hand-made signals, batching."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.signal import find_peaks

from datafarm.errors import InputError
from datafarm.trajectory import (
    BAND_AND_SPECTRAL,
    DESCRIPTOR_GROUPS,
    DESCRIPTOR_NAMES,
    descriptors,
    descriptors_batch,
    ldlj,
    sparc,
)
from datafarm.trajectory.descriptors import (
    DJ_FLOOR,
    _sign_changes,
    _spectral_shape,
)

FS = 15.0


def _times(n: int, fs: float = FS) -> np.ndarray:
    return np.arange(n) / fs


def _one_joint(x: np.ndarray, joint: int = 0) -> np.ndarray:
    """(T, 7) trajectory moving only `joint` along x (T,), the others at fixed values."""
    q = np.tile(np.linspace(-0.5, 0.5, 7), (len(x), 1))
    q[:, joint] += x
    return q


def test_names_groups_and_order() -> None:
    assert len(DESCRIPTOR_NAMES) == 113 == len(set(DESCRIPTOR_NAMES))
    assert DESCRIPTOR_NAMES[:8] == (*(f"vel_mean_j{k}" for k in range(1, 8)), "vel_std_j1")
    assert DESCRIPTOR_NAMES[97] == "bandfrac_high_j7"
    assert DESCRIPTOR_NAMES[98:] == (
        "path_len_per_s", "straightness", "speed_mean", "speed_std", "speed_max", "frac_moving",
        "sparc", "ldlj", "submov_per_sec", "spec_centroid", "spec_bandwidth", "spec_entropy",
        "bandfrac_low_speed", "bandfrac_mid_speed", "bandfrac_high_speed",
    )  # fmt: skip
    sizes = {g: len(n) for g, n in DESCRIPTOR_GROUPS.items()}
    assert sizes == {
        "velocity": 28, "acceleration_jerk": 35, "extent_reversals": 14, "spectral_band": 21,
        "path_geometry": 2, "speed": 4, "smoothness": 3, "spectral_shape": 6,
    }  # fmt: skip
    assert len(BAND_AND_SPECTRAL) == 27 and "bandfrac_mid_j4" in BAND_AND_SPECTRAL
    assert "spec_entropy" in BAND_AND_SPECTRAL and "sparc" not in BAND_AND_SPECTRAL


# --------------------------------------------------------------------------- the release's definition
# An independent, one-signal-at-a-time computation of the DATAFARM release's fingerprint
# (`SamratSahoo/DATAFARM`, encoder/features.py), written from its definitions with plain loops.
# It returns NaN where the release does; the tests compare on signals where it does not.

_EPS = 1e-12


def _release_band_shares(x: np.ndarray, fs: float) -> list[float]:
    x = x - x.mean()
    if x.size < 8 or np.allclose(x, 0):
        return [math.nan] * 3
    power = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    freqs = np.fft.rfftfreq(x.size, 1.0 / fs)
    power[0] = 0.0
    total = power.sum()
    if total < _EPS:
        return [math.nan] * 3
    return [
        float(power[(freqs >= lo) & (freqs < hi)].sum() / total) for lo, hi in ((0, 0.5), (0.5, 2), (2, 7.5))
    ]


def _release_sparc(s: np.ndarray, fs: float) -> float:
    if s.size < 4 or np.allclose(s, s[0]):
        return math.nan
    nfft = int(2 ** (math.ceil(math.log2(s.size)) + 4))
    f = np.arange(nfft) * fs / nfft
    mag = np.abs(np.fft.fft(s, nfft))
    mag = mag / (mag.max() + _EPS)
    keep = f <= min(10.0, fs / 2)
    f, mag = f[keep], mag[keep]
    idx = np.nonzero(mag >= 0.05)[0]
    if idx.size < 2:
        return math.nan
    f, mag = f[idx[0] : idx[-1] + 1], mag[idx[0] : idx[-1] + 1]
    return -float(np.sum(np.hypot(np.diff(f) / (f[-1] - f[0] + _EPS), np.diff(mag))))


def _release_ldlj(s: np.ndarray, fs: float) -> float:
    dt = 1.0 / fs
    peak = np.abs(s).max()
    if s.size < 4 or peak < _EPS:
        return math.nan
    second = np.gradient(np.gradient(s, dt), dt)
    dlj = (s.size * dt) ** 3 / peak**2 * np.sum(second**2) * dt
    return -math.log(dlj) if dlj >= _EPS else math.nan


def _release_speed_shape(s: np.ndarray, fs: float) -> list[float]:
    s = s - s.mean()
    if s.size < 4 or np.allclose(s, 0):
        return [math.nan] * 3
    power = np.abs(np.fft.rfft(s)) ** 2
    power[0] = 0.0
    if power.sum() < _EPS:
        return [math.nan] * 3
    p = power / power.sum()
    freqs = np.fft.rfftfreq(s.size, 1.0 / fs)
    centroid = float(np.sum(freqs * p))
    spread = float(np.sqrt(np.sum((freqs - centroid) ** 2 * p)))
    nz = p[p > 0]
    return [centroid, spread, float(-np.sum(nz * np.log(nz)) / math.log(p.size))]


def _release_fingerprint(q: np.ndarray, fs: float = FS) -> dict[str, float]:
    dt = 1.0 / fs
    duration = q.shape[0] / fs
    v = np.gradient(q, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    jerk = np.gradient(a, dt, axis=0)
    out: dict[str, float] = {}
    for k in range(7):
        av, aa, aj = np.abs(v[:, k]), np.abs(a[:, k]), np.abs(jerk[:, k])
        per = {
            "vel_mean": av.mean(), "vel_std": av.std(), "vel_max": av.max(), "vel_p95": np.percentile(av, 95),
            "acc_mean": aa.mean(), "acc_std": aa.std(), "acc_max": aa.max(),
            "jerk_mean": aj.mean(), "jerk_max": aj.max(), "rom": q[:, k].max() - q[:, k].min(),
        }  # fmt: skip
        signs = [1.0 if x >= 0 else -1.0 for x in v[:, k]]
        per["vsign"] = sum(s0 != s1 for s0, s1 in itertools.pairwise(signs)) / (duration + _EPS)
        low, mid, high = _release_band_shares(v[:, k], fs)
        per |= {"bandfrac_low": low, "bandfrac_mid": mid, "bandfrac_high": high}
        out |= {f"{name}_j{k + 1}": float(value) for name, value in per.items()}
    speed = np.linalg.norm(v, axis=1)
    length = float(sum(np.linalg.norm(q[i + 1] - q[i]) for i in range(q.shape[0] - 1)))
    peaks = find_peaks(speed, prominence=0.05 * (speed.max() + _EPS))[0]
    centroid, spread, entropy = _release_speed_shape(speed, fs)
    low, mid, high = _release_band_shares(speed, fs)
    whole = {
        "path_len_per_s": length / (duration + _EPS),
        "straightness": float(np.linalg.norm(q[-1] - q[0])) / (length + _EPS),
        "speed_mean": speed.mean(), "speed_std": speed.std(), "speed_max": speed.max(),
        "frac_moving": np.mean(speed > 0.02),
        "sparc": _release_sparc(speed, fs), "ldlj": _release_ldlj(speed, fs),
        "submov_per_sec": len(peaks) / (duration + _EPS),
        "spec_centroid": centroid, "spec_bandwidth": spread, "spec_entropy": entropy,
        "bandfrac_low_speed": low, "bandfrac_mid_speed": mid, "bandfrac_high_speed": high,
    }  # fmt: skip
    return out | {name: float(value) for name, value in whole.items()}


def _min_jerk(n: int, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)[:, None]
    return q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def _test_signals(rng: np.random.Generator) -> dict[str, np.ndarray]:
    t = _times(97)
    ramp = np.linspace(-0.4, 0.3, 7)[None, :] + 0.05 * t[:, None] * np.arange(1, 8)
    return {
        "random_walk_90": np.cumsum(rng.normal(scale=0.02, size=(90, 7)), axis=0),
        "random_walk_61": np.cumsum(rng.normal(scale=0.01, size=(61, 7)), axis=0),
        "sine_on_ramp_97": ramp + 0.1 * np.sin(2 * np.pi * 1.0 * t)[:, None],
        "min_jerk_66": _min_jerk(66, np.zeros(7), np.linspace(0.5, -0.6, 7)),
        "reach_and_wobble_150": _min_jerk(150, np.full(7, 0.2), np.linspace(-0.5, 0.8, 7))
        + 0.01 * np.sin(2 * np.pi * 2.5 * _times(150))[:, None] * rng.normal(size=7),
    }


def test_descriptors_match_the_release_definition(rng: np.random.Generator) -> None:
    for name, q in _test_signals(rng).items():
        ours = descriptors(q)
        release = _release_fingerprint(q)
        assert all(math.isfinite(x) for x in release.values()), name  # no edge case among these
        for key in DESCRIPTOR_NAMES:
            assert ours[key] == pytest.approx(release[key], rel=1e-6, abs=1e-9), f"{name}: {key}"


def test_sparc_matches_the_published_reference_value() -> None:
    t = np.arange(-1.0, 1.0, 0.01)
    v = np.exp(-5 * t**2)
    assert sparc(v, 100.0) == pytest.approx(-1.41403, abs=1e-4)  # Balasubramanian et al.'s example
    assert ldlj(v, 100.0) == pytest.approx(_release_ldlj(v, 100.0), rel=1e-12)


def _sparc_literal(v: np.ndarray, fs: float, fc: float) -> float:
    """SPARC written step by step over the full two-sided FFT, as a cross-check."""
    nfft = int(2 ** (math.ceil(math.log2(len(v))) + 4))
    f = np.arange(nfft) * fs / nfft
    M = np.abs(np.fft.fft(v, nfft))
    M = M / M.max()
    keep = f <= fc
    f, M = f[keep], M[keep]
    idx = np.nonzero(M >= 0.05)[0]
    f, M = f[idx[0] : idx[-1] + 1], M[idx[0] : idx[-1] + 1]
    return -float(np.sum(np.sqrt((np.diff(f) / (f[-1] - f[0])) ** 2 + np.diff(M) ** 2)))


def test_sparc_cutoff_is_limited_by_nyquist(rng: np.random.Generator) -> None:
    t = _times(60)
    v = np.exp(-((t - 2.0) ** 2) / 0.3) + 0.05 * rng.random(60)
    assert sparc(v, FS) == pytest.approx(_sparc_literal(v, FS, 7.5), abs=1e-10)
    assert sparc(v, FS) == sparc(v, FS, fc=7.5)
    # At 100 Hz the 10 Hz cut-off applies as given.
    v100 = np.exp(-((np.arange(300) / 100 - 1.5) ** 2) / 0.1) + 0.02 * rng.random(300)
    assert sparc(v100, 100.0) == pytest.approx(_sparc_literal(v100, 100.0, 10.0), abs=1e-10)
    # A jerkier profile (two bumps) is less smooth than one bump.
    two = np.exp(-((t - 1.3) ** 2) / 0.05) + np.exp(-((t - 2.7) ** 2) / 0.05)
    assert sparc(two, FS) < sparc(np.exp(-((t - 2.0) ** 2) / 0.3), FS)


def test_ldlj_and_sparc_are_finite_for_constant_and_zero_speed() -> None:
    assert ldlj(np.full(40, 0.3), FS) == pytest.approx(-math.log(DJ_FLOOR))
    assert ldlj(np.zeros(40), FS) == pytest.approx(-math.log(DJ_FLOOR))
    assert sparc(np.zeros(40), FS) == 0.0
    assert sparc(np.full(40, 0.3), FS) == 0.0  # the release: no SPARC for a constant speed


def test_interior_kinematics_of_a_quadratic_are_exact() -> None:
    t = _times(46)  # 46 frames, t_n = 46 / 15 s
    d = descriptors(_one_joint(0.5 * t**2, joint=2))
    # Inside, central differences are exact on a quadratic: v = t, a = 1. At the ends numpy's
    # first-order one-sided difference reads the step's midpoint: v = t -/+ h / 2.
    h = 1 / FS
    v = np.concatenate([[h / 2], t[1:-1], [t[-1] - h / 2]])
    assert d["vel_mean_j3"] == pytest.approx(v.mean())
    assert d["vel_std_j3"] == pytest.approx(v.std())
    assert d["vel_max_j3"] == pytest.approx(t[-1] - h / 2)
    assert d["acc_max_j3"] == pytest.approx(1.0)
    assert d["rom_j3"] == pytest.approx(0.5 * t[-1] ** 2)
    assert d["vel_max_j1"] == 0.0 and d["rom_j1"] == 0.0
    assert d["vsign_j3"] == 0.0
    assert d["speed_max"] == pytest.approx(t[-1] - h / 2)


def test_straight_constant_speed_line() -> None:
    c = np.array([0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.2])  # rad/s
    t = _times(60)  # duration 60 / 15 = 4 s, the last frame at 59 / 15 s
    q = 0.2 + t[:, None] * c
    d = descriptors(q)
    speed = float(np.linalg.norm(c))
    assert d["straightness"] == pytest.approx(1.0)
    assert d["path_len_per_s"] == pytest.approx(speed * 59 / 60)
    assert d["speed_mean"] == pytest.approx(speed)
    assert d["speed_std"] == pytest.approx(0.0, abs=1e-12)
    assert d["frac_moving"] == 1.0
    assert d["submov_per_sec"] == 0.0
    assert d["ldlj"] == pytest.approx(-math.log(DJ_FLOOR))
    # A constant speed has no power once its mean is removed: no band, centroid or entropy.
    for name in ("bandfrac_low_speed", "bandfrac_mid_speed", "bandfrac_high_speed", "spec_centroid"):
        assert d[name] == 0.0
    assert d["spec_entropy"] == 0.0
    for k in range(7):
        assert d[f"rom_j{k + 1}"] == pytest.approx(abs(c[k]) * 59 / 15)
    # Out and back along the same line ends where it started.
    back = np.concatenate([q, q[-2::-1]])
    assert descriptors(back)["straightness"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("freq", "band"), [(0.2, "low"), (1.0, "mid"), (3.0, "high"), (7.0, "high")])
def test_pure_sinusoid_band_fractions(freq: float, band: str) -> None:
    t = _times(150)  # 10 s: bins every 0.1 Hz, each test frequency on a bin
    d = descriptors(_one_joint(0.2 * np.sin(2 * np.pi * freq * t), joint=4))
    fractions = {b: d[f"bandfrac_{b}_j5"] for b in ("low", "mid", "high")}
    assert sum(fractions.values()) <= 1.0 + 1e-12  # the Nyquist bin is in the total, in no band
    # The Hann window spreads a bin's power over its neighbours, all inside the same band.
    assert fractions[band] > 0.99
    assert d["bandfrac_low_j1"] == 0.0  # a joint that does not move has no power anywhere


def test_a_sinusoid_on_a_ramp_is_all_mid_band() -> None:
    """q = c t + A sin(2 pi t): v = c + 2 pi A cos(2 pi t). Removing the mean removes the ramp's
    constant velocity exactly, so all the power is the 1 Hz cosine's, in the mid band; with the
    DC kept (no mean removal) the ramp would put c^2 / (c^2 + (2 pi A)^2 / 2) of it in the low band."""
    t = _times(150)  # 10 whole periods: the cosine's samples have zero mean
    c, A = 0.3, 0.02  # the ramp's velocity outweighs the oscillation's amplitude 2 pi A = 0.126
    d = descriptors(_one_joint(c * t + A * np.sin(2 * np.pi * t), joint=3))
    assert d["bandfrac_mid_j4"] == pytest.approx(1.0, abs=2e-3)
    assert d["bandfrac_low_j4"] == pytest.approx(0.0, abs=2e-3)
    dc_share = c**2 / (c**2 + (2 * np.pi * A) ** 2 / 2)
    assert dc_share > 0.9  # what the DC-keeping definition put in the low band


def test_a_3_hz_burst_is_all_high_band() -> None:
    """A Gaussian-windowed 3 Hz oscillation (envelope sd sigma = 0.5 s) has a Gaussian power
    spectrum about 3 Hz of sd 1 / (2 sqrt(2) pi sigma) = 0.225 Hz: 2 Hz lies 4.4 sd below, so
    under 1e-5 of its power is outside the high band (the Hann window narrows it further)."""
    t = _times(120)
    x = 0.01 * np.exp(-((t - 4.0) ** 2) / (2 * 0.5**2)) * np.cos(2 * np.pi * 3.0 * t)
    v = np.gradient(x, 1 / FS)
    shares = _release_band_shares(v, FS)
    d = descriptors(_one_joint(x, joint=6))
    assert d["bandfrac_high_j7"] == pytest.approx(shares[2], abs=1e-12)
    assert d["bandfrac_high_j7"] > 1 - 1e-4
    assert d["bandfrac_low_j7"] + d["bandfrac_mid_j7"] < 1e-4


def test_sinusoid_reversals_and_rom() -> None:
    t = _times(150)
    d = descriptors(_one_joint(0.2 * np.sin(2 * np.pi * 1.0 * t), joint=1))
    # v ~ cos(2 pi t) crosses zero at 0.25 + 0.5 k s: 20 times within the 150 / 15 = 10 s.
    assert d["vsign_j2"] == pytest.approx(20 / 10)
    samples = 0.2 * np.sin(2 * np.pi * t)
    assert d["rom_j2"] == pytest.approx(samples.max() - samples.min())


def test_sign_changes_count_a_zero_as_positive() -> None:
    v = np.array([1.0, 0.0, -2.0, 0.0, 0.0, -1.0, 3.0, 0.0, 0.0])[None, :, None]
    # signs + + - + + - + + +: four changes (the release's convention: sign 0 -> +1)
    assert _sign_changes(np.repeat(v, 7, axis=2)).tolist() == [[4] * 7]
    assert _sign_changes(np.zeros((1, 5, 7))).tolist() == [[0] * 7]


def test_frac_moving_threshold() -> None:
    # 0.03 rad/s for the first 15 steps, then still; the kink frame has v = 0.015 < 0.02.
    x = np.concatenate([0.03 * _times(16), np.full(15, 0.03 * 15 / FS)])
    d = descriptors(_one_joint(x))
    assert d["frac_moving"] == pytest.approx(15 / 31)
    d2 = descriptors(_one_joint(0.019 * _times(31)))
    assert d2["frac_moving"] == 0.0


def test_submovement_count_ignores_small_ripples() -> None:
    t = _times(121)
    bumps = np.exp(-((t - 2.0) ** 2) / 0.2) + 0.8 * np.exp(-((t - 6.0) ** 2) / 0.2)
    for ripple, expected in ((0.005, 2), (0.2, None)):
        v = 0.1 + bumps + ripple * np.sin(2 * np.pi * 3.0 * t)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1])) / FS])  # integrate the speed
        d = descriptors(_one_joint(x))
        n_peaks = d["submov_per_sec"] * (121 / FS)
        if expected is None:
            assert n_peaks > 10  # ripples above 5 % of the peak count as submovements
        else:
            assert n_peaks == pytest.approx(expected)


def test_spectral_shape_of_a_speed_with_one_ac_bin() -> None:
    t = _times(150)
    speed = 1.0 + 0.5 * np.cos(2 * np.pi * 1.0 * t)  # the mean removed, all power is at 1 Hz
    centroid, bandwidth, entropy, low, mid, high = _spectral_shape(speed[None], FS)[0]
    assert centroid == pytest.approx(1.0, abs=1e-12)
    assert bandwidth == pytest.approx(0.0, abs=1e-6)
    assert entropy == pytest.approx(0.0, abs=1e-12)
    # numpy's symmetric Hann window leaks 1e-7 of the bin's power beyond its neighbours.
    assert mid == pytest.approx(1.0, abs=1e-6) and low < 1e-6 and high < 1e-6


def test_edge_cases_get_the_documented_finite_values() -> None:
    still = np.tile(np.linspace(-1, 1, 7), (30, 1))
    d = descriptors(still)
    assert all(math.isfinite(v) for v in d.values())
    assert d["straightness"] == 0.0 and d["sparc"] == 0.0 and d["vsign_j3"] == 0.0
    spectral = [n for n in DESCRIPTOR_NAMES if n.startswith(("bandfrac_", "spec_"))]
    assert all(d[n] == 0.0 for n in spectral)
    # Too short for the release's band fractions (8 frames) and spectra (4): zeros, and finite.
    for n in (3, 5, 7):
        short = descriptors(_one_joint(0.1 * np.sin(np.arange(n))))
        assert all(math.isfinite(v) for v in short.values())
        assert short["bandfrac_low_j1"] == short["bandfrac_mid_j1"] == short["bandfrac_high_j1"] == 0.0
        assert (short["spec_entropy"] == 0.0) == (n < 4)
    zeros = descriptors(np.zeros((20, 7)))
    assert all(math.isfinite(v) for v in zeros.values()) and zeros["path_len_per_s"] == 0.0


def test_batch_equals_per_row(rng: np.random.Generator) -> None:
    B, T = 40, 90
    q = np.cumsum(rng.normal(scale=0.02, size=(B, T, 7)), axis=1)
    lengths = rng.integers(3, T + 1, size=B)
    lengths[:6] = [3, 4, T, T, 30, 30]
    padded = q.copy()
    padded[np.arange(T)[None, :] >= lengths[:, None]] = np.nan  # padding content must not matter
    out = descriptors_batch(padded, lengths)
    assert out.shape == (B, 113) and np.all(np.isfinite(out))
    for b in range(B):
        row = np.array(list(descriptors(q[b, : lengths[b]]).values()))
        np.testing.assert_allclose(out[b], row, rtol=1e-12, atol=1e-12, err_msg=f"row {b}")


def test_invalid_inputs_raise() -> None:
    with pytest.raises(InputError, match=r"\(T >= 3, 7\)"):
        descriptors(np.zeros((2, 7)))
    q = np.zeros((10, 7))
    q[4, 2] = np.inf
    with pytest.raises(InputError, match="frame 4"):
        descriptors(q)
    with pytest.raises(InputError, match=r"lengths\[1\]"):
        descriptors_batch(np.zeros((2, 10, 7)), np.array([5, 11]))
    with pytest.raises(InputError, match="integers"):
        descriptors_batch(np.zeros((2, 10, 7)), np.array([5.0, 6.0]))
    with pytest.raises(InputError, match="speed"):
        sparc(np.array([1.0]), FS)
