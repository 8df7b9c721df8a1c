"""The one percentile the benchmarks report: linear between the two nearest ranks (numpy's default)."""
from __future__ import annotations


def percentile(xs, q: float) -> float:
    """The q-quantile (q in [0, 1]) of xs, NaN for no values."""
    s = sorted(xs)
    if not s:
        return float("nan")
    k = (len(s) - 1) * q
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)
