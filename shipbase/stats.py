"""Bounded estimators for long runs: percentiles without keeping the samples.

:class:`LogHistogram` counts samples in fixed bins, logarithmic in the
magnitude (``per_decade`` bins per factor of ten from ``lo`` to ``hi``, both
signs, and an exact-zero bin); min and max are kept exactly. A percentile is
the geometric centre of the bin holding that rank, clamped to [min, max]: with
the default 100 bins per decade it is within 1.2 % (relative) of the exact
sample percentile for magnitudes in [lo, hi], exact for zeros, and the
endpoints (p0, p100) are exact. Memory: a fixed array (2 * 100 * 12 bins).
Merging two histograms (:meth:`merge`) is adding their counts.
"""

from __future__ import annotations

import math

import numpy as np


class LogHistogram:
    def __init__(self, lo: float = 1e-3, hi: float = 1e9, per_decade: int = 100) -> None:
        self.lo, self.hi, self.per_decade = float(lo), float(hi), int(per_decade)
        self.nbins = int(math.ceil(math.log10(hi / lo) * per_decade))
        self.pos = np.zeros(self.nbins, np.int64)
        self.neg = np.zeros(self.nbins, np.int64)
        self.zero = 0
        self.n = 0
        self.min = math.inf
        self.max = -math.inf

    def _bins(self, mag: np.ndarray) -> np.ndarray:
        k = np.floor(np.log10(np.clip(mag, self.lo, self.hi) / self.lo) * self.per_decade).astype(np.int64)
        return np.clip(k, 0, self.nbins - 1)

    def add(self, values) -> None:
        v = np.asarray(values, dtype=np.float64).ravel()
        v = v[np.isfinite(v)]
        if v.size == 0:
            return
        self.n += v.size
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))
        self.zero += int(np.count_nonzero(v == 0.0))
        p, q = v[v > 0], -v[v < 0]
        if p.size:
            self.pos += np.bincount(self._bins(p), minlength=self.nbins)
        if q.size:
            self.neg += np.bincount(self._bins(q), minlength=self.nbins)

    def merge(self, other: "LogHistogram") -> None:
        self.pos += other.pos
        self.neg += other.neg
        self.zero += other.zero
        self.n += other.n
        self.min, self.max = min(self.min, other.min), max(self.max, other.max)

    def _centre(self, k: int) -> float:
        return self.lo * 10.0 ** ((k + 0.5) / self.per_decade)

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100); NaN without samples."""
        if self.n == 0:
            return math.nan
        if q <= 0:
            return self.min
        if q >= 100:
            return self.max
        rank = q / 100.0 * (self.n - 1)  # the sample of this rank (0-based), as numpy's "nearest" would
        target = int(math.floor(rank + 0.5))
        # the order: negatives from the largest magnitude down, zeros, positives up
        counts = np.concatenate([self.neg[::-1], [self.zero], self.pos])
        k = int(np.searchsorted(np.cumsum(counts), target + 1))
        nb = self.nbins
        if k < nb:
            v = -self._centre(nb - 1 - k)
        elif k == nb:
            v = 0.0
        else:
            v = self._centre(k - nb - 1)
        return float(min(max(v, self.min), self.max))

    def to_dict(self) -> dict:
        return {"lo": self.lo, "hi": self.hi, "per_decade": self.per_decade, "n": self.n, "zero": self.zero,
                "min": self.min if self.n else None, "max": self.max if self.n else None,
                "pos": {int(k): int(c) for k, c in enumerate(self.pos) if c},
                "neg": {int(k): int(c) for k, c in enumerate(self.neg) if c}}

    @classmethod
    def from_dict(cls, d: dict) -> "LogHistogram":
        h = cls(d["lo"], d["hi"], d["per_decade"])
        h.n, h.zero = int(d["n"]), int(d["zero"])
        if h.n:
            h.min, h.max = float(d["min"]), float(d["max"])
        for k, c in d["pos"].items():
            h.pos[int(k)] = c
        for k, c in d["neg"].items():
            h.neg[int(k)] = c
        return h
