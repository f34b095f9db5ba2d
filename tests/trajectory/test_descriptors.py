"""The 113 motion descriptors: names, SPARC/LDLJ reference values, hand-made signals, batching."""

from __future__ import annotations

import math

import numpy as np
import pytest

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
    _power_one_sided,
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


def test_sparc_and_ldlj_match_the_authors_reference_values() -> None:
    t = np.arange(-1.0, 1.0, 0.01)
    v = np.exp(-5 * t**2)
    assert sparc(v, 100.0) == pytest.approx(-1.41403, abs=1e-4)
    assert ldlj(v, 100.0) == pytest.approx(-5.81636, abs=1e-4)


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
    assert sparc(v, FS) == pytest.approx(_sparc_literal(v, FS, 7.5), abs=1e-12)
    assert sparc(v, FS) == sparc(v, FS, fc=7.5)
    # At 100 Hz the 10 Hz cut-off applies as given.
    v100 = np.exp(-((np.arange(300) / 100 - 1.5) ** 2) / 0.1) + 0.02 * rng.random(300)
    assert sparc(v100, 100.0) == pytest.approx(_sparc_literal(v100, 100.0, 10.0), abs=1e-12)
    # A jerkier profile (two bumps) is less smooth than one bump.
    two = np.exp(-((t - 1.3) ** 2) / 0.05) + np.exp(-((t - 2.7) ** 2) / 0.05)
    assert sparc(two, FS) < sparc(np.exp(-((t - 2.0) ** 2) / 0.3), FS)


def test_ldlj_is_finite_for_constant_and_zero_speed() -> None:
    assert ldlj(np.full(40, 0.3), FS) == pytest.approx(-math.log(DJ_FLOOR))
    assert ldlj(np.zeros(40), FS) == pytest.approx(-math.log(DJ_FLOOR))
    assert sparc(np.zeros(40), FS) == 0.0


def test_quadratic_joint_gives_exact_kinematics() -> None:
    t = _times(46)  # t_n = 3 s
    d = descriptors(_one_joint(0.5 * t**2, joint=2))
    # v = t, a = 1, j = 0 exactly (central differences are exact on quadratics).
    assert d["vel_mean_j3"] == pytest.approx(t.mean())
    assert d["vel_std_j3"] == pytest.approx(t.std())
    assert d["vel_max_j3"] == pytest.approx(3.0)
    assert d["vel_p95_j3"] == pytest.approx(np.percentile(t, 95))
    assert d["acc_mean_j3"] == pytest.approx(1.0)
    assert d["acc_std_j3"] == pytest.approx(0.0, abs=1e-9)
    assert d["acc_max_j3"] == pytest.approx(1.0)
    assert d["jerk_max_j3"] == pytest.approx(0.0, abs=1e-7)
    assert d["rom_j3"] == pytest.approx(4.5)
    assert d["vel_max_j1"] == 0.0 and d["rom_j1"] == 0.0
    assert d["vsign_j3"] == 0.0
    assert d["speed_max"] == pytest.approx(3.0)


def test_straight_constant_speed_line() -> None:
    c = np.array([0.1, -0.2, 0.05, 0.3, 0.0, -0.1, 0.2])  # rad/s
    t = _times(61)  # 4 s
    q = 0.2 + t[:, None] * c
    d = descriptors(q)
    speed = float(np.linalg.norm(c))
    assert d["straightness"] == pytest.approx(1.0)
    assert d["path_len_per_s"] == pytest.approx(speed)
    assert d["speed_mean"] == pytest.approx(speed)
    assert d["speed_std"] == pytest.approx(0.0, abs=1e-12)
    assert d["frac_moving"] == 1.0
    assert d["submov_per_sec"] == 0.0
    assert d["ldlj"] == pytest.approx(-math.log(DJ_FLOOR))
    # All of a constant speed's power is at DC.
    assert d["bandfrac_low_speed"] == pytest.approx(1.0)
    assert d["spec_centroid"] == pytest.approx(0.0, abs=1e-9)
    assert d["spec_entropy"] == pytest.approx(0.0, abs=1e-9)
    for k in range(7):
        assert d[f"rom_j{k + 1}"] == pytest.approx(abs(c[k]) * 4.0)
    # A detour halves straightness: out and back along the same line ends where it started.
    back = np.concatenate([q, q[-2::-1]])
    assert descriptors(back)["straightness"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("freq", "band"), [(0.2, "low"), (1.0, "mid"), (3.0, "high"), (7.0, "high")])
def test_pure_sinusoid_band_fractions(freq: float, band: str) -> None:
    t = _times(150)  # 10 s: bins every 0.1 Hz, each test frequency on a bin
    d = descriptors(_one_joint(0.2 * np.sin(2 * np.pi * freq * t), joint=4))
    fractions = {b: d[f"bandfrac_{b}_j5"] for b in ("low", "mid", "high")}
    assert sum(fractions.values()) == pytest.approx(1.0)
    # The one-sided end differences leak a little power out of the sinusoid's bin.
    assert fractions[band] > 0.95
    assert d["bandfrac_low_j1"] == 0.0  # a joint that does not move has no power anywhere


def test_sinusoid_reversals_and_rom() -> None:
    t = _times(150)
    d = descriptors(_one_joint(0.2 * np.sin(2 * np.pi * 1.0 * t), joint=1))
    # v ~ cos(2 pi t) crosses zero at 0.25 + 0.5 k s: 20 times within t_n = 149 / 15 s.
    assert d["vsign_j2"] == pytest.approx(20 / (149 / 15))
    samples = 0.2 * np.sin(2 * np.pi * t)
    assert d["rom_j2"] == pytest.approx(samples.max() - samples.min())


def test_sign_changes_skip_exact_zeros() -> None:
    v = np.array([1.0, 0.0, -2.0, 0.0, 0.0, -1.0, 3.0, 0.0, 0.0])[None, :, None]
    assert _sign_changes(np.repeat(v, 7, axis=2)).tolist() == [[2] * 7]
    assert _sign_changes(np.zeros((1, 5, 7))).tolist() == [[0] * 7]


def test_frac_moving_threshold() -> None:
    # 0.03 rad/s for the first 15 steps, then still; the kink frame has v = 0.015 < 0.02.
    x = np.concatenate([0.03 * _times(16), np.full(15, 0.03 * 15 / FS)])
    d = descriptors(_one_joint(x))
    assert d["frac_moving"] == pytest.approx(15 / 31)
    d2 = descriptors(_one_joint(0.019 * _times(31)))
    assert d2["frac_moving"] == 0.0


def test_submovement_count_ignores_small_ripples() -> None:
    t = _times(121)  # 8 s
    bumps = np.exp(-((t - 2.0) ** 2) / 0.2) + 0.8 * np.exp(-((t - 6.0) ** 2) / 0.2)
    for ripple, expected in ((0.005, 2), (0.2, None)):
        v = 0.1 + bumps + ripple * np.sin(2 * np.pi * 3.0 * t)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1])) / FS])  # integrate the speed
        d = descriptors(_one_joint(x))
        n_peaks = d["submov_per_sec"] * (120 / FS)
        if expected is None:
            assert n_peaks > 10  # ripples above 5 % of the peak count as submovements
        else:
            assert n_peaks == pytest.approx(expected)


def test_spectral_shape_of_a_two_bin_speed() -> None:
    t = _times(150)
    speed = 1.0 + 0.5 * np.cos(2 * np.pi * 1.0 * t)  # DC power 150^2, 1 Hz power 2 (150 / 4)^2
    S0, S1 = 22500 / 25312.5, 2812.5 / 25312.5
    c = S1 * 1.0
    out = _spectral_shape(speed[None], FS)[0]
    np.testing.assert_allclose(
        out,
        [c, math.sqrt(S0 * c**2 + S1 * (1 - c) ** 2), -(S0 * math.log(S0) + S1 * math.log(S1)) / math.log(76),
         S0, S1, 0.0],
        atol=1e-12,
    )  # fmt: skip


def test_one_sided_power_obeys_parseval(rng: np.random.Generator) -> None:
    for n in (30, 31):
        x = rng.normal(size=(2, n, 7))
        np.testing.assert_allclose(_power_one_sided(x).sum(axis=1), n * (x**2).sum(axis=1))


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


def test_stationary_trajectory_is_finite() -> None:
    d = descriptors(np.tile(np.linspace(-1, 1, 7), (30, 1)))
    assert all(math.isfinite(v) for v in d.values())
    assert d["straightness"] == 1.0 and d["sparc"] == 0.0 and d["bandfrac_low_speed"] == 0.0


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
