r"""Exact, mergeable settling statistics: memory independent of the number of trials.

A settling time is a whole number of servo periods after the first sample at or after the profile
end, plus an offset below one period that is the same for every trial of a study
(:func:`niasa_jax.engine.metrics.finish_metrics`).  So a band's settling times are described exactly by

* an integer **histogram of the settle index** (one bin per servo sample, plus one for "not
  settled"), with the settling time each bin stands for; and
* **exact sums** $\sum t$ and $\sum t^2$ over the settled trials, kept as rational numbers (every
  float64 is a dyadic rational, so sums of them are exact in integer arithmetic, whatever the order).

From these, :meth:`SettleStats.summary` gives the numbers of
:func:`niasa_jax.engine.batch.summarize_tolerance`: the mean and std (ddof = 1) of the settled trials,
correctly rounded from the exact sums; the median and p95 with NumPy's linear interpolation between
order statistics read off the histogram (bit for bit ``np.quantile`` of the trials, tested), i.e.
resolved to the servo period they fall in; the settled fraction.  A study keeps
``(n_steps + 1) × 16`` bytes per band and controller (128 kB at 8 kHz and 1 s) however many trials
it runs, two processes merge by adding, and no number depends on the chunk size, the order of the
chunks or the number of processes.

**Monte Carlo error.**  ``mean_se_ms`` is std/√settled.  The reduction
$r = 100\,(1 - \bar N/\bar P)$ of the mean settling time of controller N against P on the *same*
trials gets a 95 % interval by the delta method on the paired ratio of means
(:data:`CI_METHOD`): with $s_{ci}$ = 1 if trial $i$ settled under controller $c$,
$u_{ci} = s_{ci}(t_{ci} - \bar c)$ and $R = \bar N/\bar P$,

$$\widehat{\mathrm{Var}}(R) = \frac{N}{N-1}\,\frac{1}{\bar P^2}\sum_i
   \Big(\frac{u_{Ni}}{n_N} - R\,\frac{u_{Pi}}{n_P}\Big)^2 ,\qquad
   r \pm 100\cdot 1.96\,\sqrt{\widehat{\mathrm{Var}}(R)} ,$$

which needs, besides each controller's sums, the paired cross-sums over the trials settled under
both: their count, $\sum t_N$, $\sum t_P$ and $\sum t_N t_P$ (:class:`PairedStats`).  Pairing
matters: PID and NIASA settling times of the same move are correlated (the same σ, F_C and
feedforward error), and an unpaired interval would be wider.  Coverage against repeated
independent studies: ``tests/test_stats.py`` (synthetic, known truth: 94.9 %) and
``benchmarks/ci_coverage.py`` (the simulator, the paper's study: 93.9 % pooled over the bands for
studies of 500 trials, whose PID tail makes the intervals a few percent too narrow; 94.7 % for
studies of 2,000).
"""

from __future__ import annotations

import io
import json
import math
from fractions import Fraction
from typing import Any, Sequence

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
CI_METHOD = ("delta method on the paired ratio of means (per-trial linearisation over the trials both "
             "controllers ran), normal 95 % interval")
_SENTINEL = 1e300  # an unsettled trial in the quantiles (as np.quantile on +inf -> 1e300 did)


# ----------------------------------------------------------------------------------------------
# Exact sums of float64 values


def _dyadic_parts(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """int64 mantissas ``m`` (< 2**53), shifts ``s`` >= 0 and one exponent ``e``: ``x == m * 2**(s + e)`` exactly."""
    m, ex = np.frexp(np.asarray(x, dtype=np.float64))
    mant = np.ldexp(m, 53).astype(np.int64)  # exact: a float64 has 53 significant bits
    exp = ex.astype(np.int64) - 53
    nz = mant != 0
    e0 = int(exp[nz].min()) if nz.any() else 0
    return mant, np.where(nz, exp - e0, 0), e0


def _frac(total: int, e: int) -> Fraction:
    return Fraction(total << e) if e >= 0 else Fraction(total, 1 << -e)


_LIMB = 22  # bits per limb: a limb product is < 2**44, so 2**19 of them sum exactly in int64
_BLOCK = 1 << 19


def _limbs(mant: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """int64[L, n] limbs of ``mant * 2**shift`` (:func:`_dyadic_parts`): X = Σ_k limbs[k] 2**(22k)."""
    mask = (1 << _LIMB) - 1
    top = int((shift + 53).max()) if len(mant) else 0
    out = []
    for k in range(max(1, -(-top // _LIMB))):
        o = _LIMB * k - shift  # bit of the mantissa at the limb's lowest bit
        right = np.right_shift(mant, np.clip(o, 0, 63)) & mask
        up = np.clip(-o, 0, _LIMB)
        left = np.left_shift(mant & np.right_shift(mask, up), up)
        out.append(np.where(o >= 0, right, np.where(-o >= _LIMB, 0, left)))
    return np.array(out, dtype=np.int64)


def _combine(coeffs: np.ndarray) -> int:
    """Σ_{p,q} coeffs[p, q] 2**(22 (p + q)) (or Σ_p coeffs[p] 2**(22 p)) as a Python integer."""
    c = np.atleast_2d(coeffs)
    return sum(int(c[p, q]) << (_LIMB * (p + q)) for p in range(c.shape[0]) for q in range(c.shape[1]))


def _gathered(values: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, int]:
    """Limbs of ``values[idx]`` (int64[L, n]) and the common exponent."""
    mant, shift, e = _dyadic_parts(values)
    return _limbs(mant, shift)[:, idx], e


def _blocks(n: int):
    return (slice(k, k + _BLOCK) for k in range(0, n, _BLOCK))


def indexed_sums(values: np.ndarray, idx: np.ndarray) -> tuple[Fraction, Fraction]:
    """(Σ_i v[idx_i], Σ_i v[idx_i]²) of finite float64 ``values``, exactly, in int64 limb arithmetic."""
    idx = np.asarray(idx).ravel()
    if idx.size == 0:
        return Fraction(0), Fraction(0)
    G, e = _gathered(values, idx)
    s1 = sum(_combine(G[:, b].sum(axis=1)[None, :]) for b in _blocks(idx.size))
    s2 = sum(_combine(G[:, b] @ G[:, b].T) for b in _blocks(idx.size))
    return _frac(s1, e), _frac(s2, 2 * e)


def exact_sums(x: np.ndarray) -> tuple[Fraction, Fraction]:
    """(Σx, Σx²) of finite float64 values, exactly."""
    u, inv = np.unique(np.asarray(x, dtype=np.float64), return_inverse=True)
    return indexed_sums(u, inv)


def exact_cross(a: np.ndarray, b: np.ndarray) -> tuple[Fraction, Fraction, Fraction]:
    """(Σa, Σb, Σab) of paired finite float64 values, exactly.

    Each side is reduced to its distinct values (a few thousand servo periods); the values are
    split into 22-bit limbs and summed and multiplied over the trials with int64 arithmetic.
    """
    if len(a) == 0:
        return Fraction(0), Fraction(0), Fraction(0)
    ua, ia = np.unique(np.asarray(a, np.float64), return_inverse=True)
    ub, ib = np.unique(np.asarray(b, np.float64), return_inverse=True)
    Ga, ea = _gathered(ua, ia.ravel())
    Gb, eb = _gathered(ub, ib.ravel())
    n = Ga.shape[1]
    sa = sum(_combine(Ga[:, k].sum(axis=1)[None, :]) for k in _blocks(n))
    sb = sum(_combine(Gb[:, k].sum(axis=1)[None, :]) for k in _blocks(n))
    sx = sum(_combine(Ga[:, k] @ Gb[:, k].T) for k in _blocks(n))
    return _frac(sa, ea), _frac(sb, eb), _frac(sx, ea + eb)


def _quantile(counts: np.ndarray, values: np.ndarray, q: float) -> float:
    """``np.quantile(x, q)`` (linear) of the multiset ``values[b]`` × ``counts[b]`` (bins ascending)."""
    n = int(counts.sum())
    cum = np.cumsum(counts)

    def order_stat(k: int) -> float:
        return float(values[int(np.searchsorted(cum, k, side="right"))])

    vi = (n - 1) * q
    if vi >= n - 1:
        return order_stat(n - 1)
    lo = math.floor(vi)
    gamma = vi - lo
    # np.quantile of the two neighbours with weight gamma is NumPy's own interpolation, bit for bit
    return float(np.quantile(np.array([order_stat(lo), order_stat(lo + 1)]), gamma))


# ----------------------------------------------------------------------------------------------
# One controller


def tolerance_key(tol_nm: float) -> str:
    """JSON key of a tolerance in nanometres: '3', '2.5'."""
    return f"{float(tol_nm):g}"


class SettleStats:
    """Settling statistics of one controller in every band, exact and mergeable (see the module doc).

    Attributes:
        tolerances_nm: the bands [nm].
        n_bins: settle-index bins (the study's servo samples per trial); one more counts unsettled trials.
        trials: trials added.
        counts: int64[K, n_bins + 1], trials per settle index; column ``n_bins`` = not settled.
        values: float64[K, n_bins], the settling time [s] of each bin (NaN while empty).
        uniform: every trial of a bin had exactly that settling time (always, for this simulator; if
            not, ``values`` holds the smallest and the quantiles are resolved to the servo period).
        s1, s2: Σt and Σt² [s, s²] of the settled trials per band, exact.
    """

    def __init__(self, tolerances_nm: Sequence[float], n_bins: int):
        self.tolerances_nm = [float(t) for t in tolerances_nm]
        self.n_bins = int(n_bins)
        K = len(self.tolerances_nm)
        self.trials = 0
        self.counts = np.zeros((K, self.n_bins + 1), dtype=np.int64)
        self.values = np.full((K, self.n_bins), np.nan)
        self.uniform = True
        self.s1 = [Fraction(0)] * K
        self.s2 = [Fraction(0)] * K

    @classmethod
    def from_times(cls, settle_time_s: np.ndarray, tolerances_nm: Sequence[float] | None = None) -> "SettleStats":
        """From settling times alone ([N] or [N, K], +inf = unsettled): bins are the distinct values."""
        st = np.asarray(settle_time_s, dtype=np.float64)
        st = st.reshape(len(st), -1)
        finite = np.isfinite(st)
        u, inv = np.unique(np.where(finite, st, np.inf), return_inverse=True)
        nb = int(np.isfinite(u).sum())
        index = np.where(finite, inv.reshape(st.shape), nb)
        s = cls(tolerances_nm if tolerances_nm is not None else [0.0] * st.shape[1], nb)
        s.add(st, index)
        return s

    def add(self, settle_time_s: np.ndarray, settle_index: np.ndarray) -> None:
        """Add trials: ``settle_time_s`` [N, K] (+inf = not settled) and their settle indices [N, K]."""
        st = np.asarray(settle_time_s, dtype=np.float64)
        idx = np.asarray(settle_index, dtype=np.int64)
        n, K = st.shape
        self.trials += n
        for j in range(K):
            ok = np.isfinite(st[:, j])
            b = np.where(ok, idx[:, j], self.n_bins)
            if ok.any() and (b[ok].min() < 0 or b[ok].max() >= self.n_bins):
                raise ValueError(f"settle index out of range 0..{self.n_bins - 1}")
            self.counts[j] += np.bincount(b, minlength=self.n_bins + 1)
            t, bi = st[ok, j], b[ok]
            if not t.size:
                continue
            v = np.full(self.n_bins, np.nan)
            v[bi] = t
            same = bool(np.array_equal(v[bi], t))  # every trial of a bin has the bin's time (always, here)
            if not same:
                v[:] = np.nan
                np.fmin.at(v, bi, t)
            bins = np.flatnonzero(~np.isnan(v))
            self._set_values(j, bins, v[bins], same)
            if same:  # the exact sums over the occupied bins' values, indexed by trial
                where = np.zeros(self.n_bins, dtype=np.int64)
                where[bins] = np.arange(len(bins))
                s1, s2 = indexed_sums(v[bins], where[bi])
            else:
                s1, s2 = exact_sums(t)
            self.s1[j] += s1
            self.s2[j] += s2

    def _set_values(self, j: int, bins: np.ndarray, vmin: np.ndarray, uniform: bool) -> None:
        old = self.values[j, bins]
        have = ~np.isnan(old)
        if not uniform or np.any(old[have] != vmin[have]):
            self.uniform = False
        self.values[j, bins] = np.where(have, np.fmin(old, vmin), vmin)

    def merge(self, other: "SettleStats") -> "SettleStats":
        """Add another accumulator of the same bands and bins (another chunk, another process) into this one."""
        if other.tolerances_nm != self.tolerances_nm or other.n_bins != self.n_bins:
            raise ValueError("cannot merge statistics of different bands or record lengths")
        self.trials += other.trials
        self.counts += other.counts
        self.uniform &= other.uniform
        for j in range(len(self.tolerances_nm)):
            have = ~np.isnan(other.values[j])
            bins = np.flatnonzero(have)
            self._set_values(j, bins, other.values[j, bins], True)
            self.s1[j] += other.s1[j]
            self.s2[j] += other.s2[j]
        return self

    def settled(self, j: int) -> int:
        return int(self.counts[j, : self.n_bins].sum())

    def mean_s(self, j: int) -> Fraction | None:
        n = self.settled(j)
        return self.s1[j] / n if n else None

    def sum_sq_dev(self, j: int) -> Fraction:
        """Σ(t − mean)² over the settled trials of band j [s²], exact."""
        n = self.settled(j)
        return self.s2[j] - self.s1[j] * self.s1[j] / n if n else Fraction(0)

    def band_summary(self, j: int) -> dict[str, Any]:
        """The statistics of band j in ms (see :func:`niasa_jax.engine.batch.summarize_tolerance`)."""
        n = self.trials
        k = self.settled(j)
        mean = self.mean_s(j)
        std = math.sqrt(float(self.sum_sq_dev(j) * 10**6 / (k - 1))) if k > 1 else (0.0 if k == 1 else None)
        vals = np.append(self.values[j], _SENTINEL)
        med, p95 = ((lambda x: None if x > 1e299 else x * 1e3)(_quantile(self.counts[j], vals, q)) if n else None
                    for q in (0.5, 0.95))
        return {
            "mean_ms": float(mean * 1000) if mean is not None else None,
            "std_ms": std,
            "mean_se_ms": std / math.sqrt(k) if k > 1 else None,  # type: ignore[operator]  # k > 1: std is a number
            "median_ms": med,
            "p95_ms": p95,
            "settled_fraction": k / n if n else None,
            "unsettled": int(n - k),
        }

    def summary(self) -> dict[str, dict[str, Any]]:
        """``{tolerance key: band statistics}``, the JSON's per-controller block."""
        return {tolerance_key(t): self.band_summary(j) for j, t in enumerate(self.tolerances_nm)}

    # -- serialisation (process merges) -----------------------------------------------------------

    def to_bytes(self) -> bytes:
        meta = {"tolerances_nm": self.tolerances_nm, "n_bins": self.n_bins, "trials": self.trials,
                "uniform": self.uniform, "s1": [str(f) for f in self.s1], "s2": [str(f) for f in self.s2]}
        buf = io.BytesIO()
        np.savez(buf, counts=self.counts, values=self.values, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "SettleStats":
        with np.load(io.BytesIO(data)) as z:
            meta = json.loads(z["meta"].tobytes().decode())
            s = cls(meta["tolerances_nm"], meta["n_bins"])
            s.counts, s.values = z["counts"].copy(), z["values"].copy()
        s.trials, s.uniform = meta["trials"], meta["uniform"]
        s.s1 = [Fraction(f) for f in meta["s1"]]
        s.s2 = [Fraction(f) for f in meta["s2"]]
        return s


# ----------------------------------------------------------------------------------------------
# Two controllers on the same trials


class PairedStats:
    """Cross-sums of two controllers (``base``, ``new``) over the same trials, per band.

    Per band, over the trials settled under both: their count ``nb``, Σt_base, Σt_new and
    Σt_base·t_new (exact).  With the two controllers' :class:`SettleStats` that is what the paired
    interval of the reduction needs (:meth:`reduction_ci95_pct`).
    """

    def __init__(self, base: str, new: str, n_bands: int):
        self.base, self.new = base, new
        self.trials = 0
        self.nb = [0] * n_bands
        self.sb = [Fraction(0)] * n_bands
        self.sn = [Fraction(0)] * n_bands
        self.sx = [Fraction(0)] * n_bands

    def add(self, settle_time_base: np.ndarray, settle_time_new: np.ndarray) -> None:
        """Add the same trials' settling times [N, K] under both controllers (+inf = not settled)."""
        a = np.asarray(settle_time_base, dtype=np.float64)
        b = np.asarray(settle_time_new, dtype=np.float64)
        if a.shape != b.shape:
            raise ValueError("paired statistics need the same trials under both controllers")
        self.trials += a.shape[0]
        for j in range(a.shape[1]):
            both = np.isfinite(a[:, j]) & np.isfinite(b[:, j])
            sa, sb, sx = exact_cross(a[both, j], b[both, j])
            self.nb[j] += int(both.sum())
            self.sb[j] += sa
            self.sn[j] += sb
            self.sx[j] += sx

    def merge(self, other: "PairedStats") -> "PairedStats":
        self.trials += other.trials
        for j in range(len(self.nb)):
            self.nb[j] += other.nb[j]
            self.sb[j] += other.sb[j]
            self.sn[j] += other.sn[j]
            self.sx[j] += other.sx[j]
        return self

    def reduction_var(self, base: SettleStats, new: SettleStats, j: int) -> Fraction | None:
        """The delta-method variance of R = mean_new/mean_base in band j (module doc), exact; None if undefined."""
        N, nP, nN = self.trials, base.settled(j), new.settled(j)
        mP, mN = base.mean_s(j), new.mean_s(j)
        if N < 2 or nP < 2 or nN < 2 or not mP:
            return None
        assert mN is not None  # nN >= 2 settled trials
        R = mN / mP
        cross = self.sx[j] - mP * self.sn[j] - mN * self.sb[j] + self.nb[j] * mN * mP  # Σ_both (t_N − m_N)(t_P − m_P)
        w2 = (new.sum_sq_dev(j) / (nN * nN) + R * R * base.sum_sq_dev(j) / (nP * nP) - 2 * R * cross / (nN * nP)) / (mP * mP)
        return Fraction(N, N - 1) * w2

    def reduction_ci95_pct(self, base: SettleStats, new: SettleStats,
                           reduction_pct: dict[str, float | None]) -> dict[str, list[float] | None]:
        """``{band: [lo, hi]}``: the 95 % interval around each ``reduction_pct`` [percentage points]."""
        out: dict[str, list[float] | None] = {}
        for j, t in enumerate(base.tolerances_nm):
            key = tolerance_key(t)
            var, r = self.reduction_var(base, new, j), reduction_pct.get(key)
            if var is None or r is None:
                out[key] = None
                continue
            hw = 100.0 * Z95 * math.sqrt(float(var))
            out[key] = [r - hw, r + hw]
        return out

    def to_bytes(self) -> bytes:
        return json.dumps({"base": self.base, "new": self.new, "trials": self.trials, "nb": self.nb,
                           "sb": [str(f) for f in self.sb], "sn": [str(f) for f in self.sn],
                           "sx": [str(f) for f in self.sx]}).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> "PairedStats":
        d = json.loads(data.decode())
        p = cls(d["base"], d["new"], len(d["nb"]))
        p.trials, p.nb = d["trials"], list(d["nb"])
        p.sb, p.sn, p.sx = ([Fraction(f) for f in d[k]] for k in ("sb", "sn", "sx"))
        return p


def reduction_pct(base: dict[str, Any], new: dict[str, Any], stat: str = "mean_ms") -> dict[str, float | None]:
    """100 (1 − new/base) per tolerance, for the given statistic; None where either is missing."""
    out: dict[str, float | None] = {}
    for k in base:
        b, n = base[k].get(stat), new[k].get(stat)
        out[k] = None if (b is None or n is None or b == 0) else 100.0 * (1.0 - n / b)
    return out


def max_half_width(ci: dict[str, list[float] | None]) -> float:
    """The widest half-width of a set of intervals [points]; inf when one is undefined."""
    return max((math.inf if v is None else (v[1] - v[0]) / 2 for v in ci.values()), default=math.inf)
