"""The summary's interval: Wilson's score interval for a binomial proportion."""

from __future__ import annotations

import math

from datafarm.errors import InputError

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_interval(p: float, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's interval (low, high) for a proportion p observed over n trials (n = 0: (0, 1)):
    (p + z^2 / 2n -+ z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)."""
    if not 0.0 <= p <= 1.0 or n < 0:
        raise InputError(f"wilson_interval: need 0 <= p <= 1 and n >= 0, got p={p}, n={n}")
    if n == 0:
        return 0.0, 1.0
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
