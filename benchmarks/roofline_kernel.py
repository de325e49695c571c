r"""A hand-vectorised Numba kernel of the default study: the roof the batch engine is measured against.

The same discretisation as :mod:`niasa_jax.simulate` (velocity Verlet with ``substeps`` substeps,
exact Dahl update, zero-order-hold force saturated at the force limit, quantising encoder in target
coordinates, cycloidal profile with acceleration feedforward of the trial's mass estimate, PID or
PID + NIASA with the play-operator reversal detection, every settling band, peak overshoot, reversal
count, final error), written from the equations like :mod:`niasa_jax.reference_numpy` and sharing no
code with the JAX engine.  Compiled, it needs the ``bench`` extra (``pip install -e '.[bench]'``,
Numba).  Without Numba (or with ``python=True``) the very same kernel and scalar functions run as
plain Python on NumPy scalars, without FMA contraction: thousands of times slower, but it lets the
agreement tests (tests/test_roofline_kernel.py) check the kernel's logic on a few trials where the
``test`` extra alone is installed.

How it is fast:

- trials are simulated in groups of ``lanes`` (64: 4 float64 or 8 float32 AVX-512 vectors); a
  group's state and loop invariants live in one small array (``SLOTS``) that stays in L1 for the
  whole record; each servo period is a few loops over the lanes (sample + control + metrics, then
  one per plant substep, then the bands), each vectorised by LLVM (every branch is a select) and
  with enough independent lanes in flight to hide the latency of the long ``exp`` chains;
- ``exp`` is inlined (range reduction by ln 2, the degree-13 (float64) / 7 (float32) Taylor
  polynomial, the power of two built in the exponent bits), so the Dahl updates vectorise;
  float-to-int rounding is ``rint``;
- the profile depends only on the time step (the duration and servo period are the study's, not the
  trial's): it is tabulated once per call, so a trial-step reads two numbers instead of evaluating
  a sine and a series;
- groups are split over the cores (one thread each; the kernel releases the GIL); FMA contraction
  is allowed (``fastmath={"contract"}``), nothing else of fast-math (no reassociation, NaN/inf
  semantics kept); LLVM is told to prefer 512-bit vectors on AVX-512 CPUs.

Every operation of a trial-step goes through the scalar functions below (:func:`exp_neg`,
:func:`plant_substep`, ...), so :func:`count_ops` can run the very same code in Python on counting
numbers and report the floating-point operations and ``exp`` calls per trial-step exactly.
"""

from __future__ import annotations

import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np


def _prefer_wide_vectors() -> None:
    """LLVM tunes AVX-512 CPUs to 256-bit vectors by default; the kernel's lane loops gain from 512
    (measured).  Only possible before Numba initialises, and only where the user set no features."""
    if "NUMBA_CPU_FEATURES" in os.environ or "numba" in sys.modules:
        return
    import llvmlite.binding as llvm

    features = llvm.get_host_cpu_features().flatten()
    if "+avx512f" in features:
        os.environ["NUMBA_CPU_FEATURES"] = features + ",-prefer-256-bit"


try:
    _prefer_wide_vectors()
    from numba import njit, types  # noqa: E402
    from numba.extending import intrinsic  # noqa: E402
    from llvmlite import ir  # noqa: E402
    HAVE_NUMBA = True
except ImportError:  # the ``bench`` extra is not installed: only the plain-Python kernel (python=True)
    HAVE_NUMBA = False

    def intrinsic(fn):  # never called without Numba: the plain-Python path builds 2^n with ldexp
        return fn

MIN_STEP_COUNTS = 1e-2  # play-operator steps up to this many encoder counts are rounding noise (as the engine)


@intrinsic
def _bits_to_f64(typingctx, x):
    """Reinterpret an int64 as a float64 (the vectorisable way to build 2^n)."""
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@intrinsic
def _bits_to_f32(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.FloatType())
    return types.float32(types.int32), codegen


class _Const:
    """The numeric constants of one precision, as NumPy scalars (Numba freezes them with their type)."""

    def __init__(self, dtype: Any):
        f = np.dtype(dtype).type
        self.f = f
        self.zero, self.one, self.half, self.two = f(0.0), f(1.0), f(0.5), f(2.0)
        self.log2e, self.ln2_hi, self.ln2_lo = f(1.4426950408889634), f(0.693145751953125), f(1.4286068203094173e-06)
        # 1 − e^{−a} is exactly 1 in this precision beyond a_max (e^{−a} < half an ulp of 1): clamping there
        # changes no result and keeps 2^n normal.
        self.a_max = f(40.0) if f is np.float64 else f(20.0)
        n_terms = 13 if f is np.float64 else 7
        self.poly = tuple(f(1.0 / math.factorial(i)) for i in range(n_terms, -1, -1))  # Taylor of e^r, |r| <= ln2/2
        self.bias, self.shift = (1023, 52) if f is np.float64 else (127, 23)


def _plain_lib(c: _Const) -> dict[str, Any]:
    """The primitives of :func:`_make_scalar_functions` as plain Python on NumPy scalars of the
    kernel's precision (the uncompiled kernel): the same values the Numba intrinsics give."""
    f, one = c.f, c.one

    def sel(cond, a, b):
        return a if cond else b

    def scale(n):  # 2^n, exact (n >= −58 after the a_max clamp: a normal number)
        return f(np.ldexp(one, int(n)))

    return dict(sel=sel, fmin=min, fmax=max, rint=np.rint, scale=scale, exp_call=lambda: None)


def _make_scalar_functions(c: _Const, lib: dict[str, Any] | None = None):
    """The scalar building blocks of a trial-step for one precision, jitted for the kernel; with
    ``lib`` (counting ``sel``/``fmin``/``fmax``/``rint``/``scale``/``exp_call``) plain Python, which
    is what :func:`count_ops` runs."""
    jit = lib is None
    dec = njit(inline="always") if jit else (lambda fn: fn)
    f = c.f
    poly = c.poly
    zero, one, a_max, log2e, ln2_hi, ln2_lo = c.zero, c.one, c.a_max, c.log2e, c.ln2_hi, c.ln2_lo
    if jit:
        to_float = _bits_to_f64 if f is np.float64 else _bits_to_f32
        int_t = np.int64 if f is np.float64 else np.int32
        bias, shift = int_t(c.bias), int_t(c.shift)

        @njit(inline="always")
        def sel(cond, a, b):
            return a if cond else b

        @njit(inline="always")
        def fmin(a, b):
            return min(a, b)

        @njit(inline="always")
        def fmax(a, b):
            return max(a, b)

        @njit(inline="always")
        def rint(a):
            return np.rint(a)

        @njit(inline="always")
        def scale(n):
            return to_float((int_t(n) + bias) << shift)

        @njit(inline="always")
        def exp_call():
            pass
    else:
        sel, fmin, fmax, rint, scale, exp_call = (lib[k] for k in ("sel", "fmin", "fmax", "rint", "scale", "exp_call"))

    @dec
    def exp_neg(a):
        """e^{−a} for a >= 0: n = rint(−a/ln2), r = −a − n ln2 (two-part ln2), e^r by Horner, times 2^n."""
        exp_call()
        x = -fmin(a, a_max)
        n = rint(x * log2e)
        r = (x - n * ln2_hi) - n * ln2_lo
        p = poly[0]
        for coef in poly[1:]:
            p = p * r + coef
        return p * scale(n)

    @dec
    def sign(v):
        return sel(v > zero, one, sel(v < zero, -one, zero))

    @dec
    def dahl(force, dx, sigma_over_fc, f_c):
        """F + (s F_C − F)(1 − e^{−σ|dx|/F_C}): the exact branch update for a straight increment."""
        return force + (sign(dx) * f_c - force) * (one - exp_neg(sigma_over_fc * abs(dx)))

    @dec
    def play(x_f, x_m, w, min_step):
        """Play operator of half-width w; output steps up to min_step are dropped (ties, control/play.py)."""
        pushed = fmin(fmax(x_f, x_m - w), x_m + w)
        new = sel(abs(pushed - x_f) > min_step, pushed, x_f)
        return new, new - x_f

    @dec
    def turn(step, old):
        return sel(step > zero, one, sel(step < zero, -one, old))

    @dec
    def measure(x, q, inv_q, phase, quantised):
        return sel(quantised, q * (rint(x * inv_q + phase) - phase), x)

    @dec
    def plant_substep(x, v, fr, u, h, kick, b, inv_damp, sigma_over_fc, f_c):
        """Velocity Verlet with the exact Dahl update and the implicit viscous half-kick."""
        v_half = v + kick * (u - fr - b * v)
        x_new = x + h * v_half
        f_new = dahl(fr, x_new - x, sigma_over_fc, f_c)
        v_new = (v_half + kick * (u - f_new)) * inv_damp
        return x_new, v_new, f_new

    @dec
    def niasa(integral, prev_e, x_f, s_dir, f_hat, ref, meas, dt, kp, kd_over_dt, w, min_step, sh_over_fch, f_c_hat,
              sigma_hat, inv_fch, inv_tau):
        """PID + NIASA (eq. 13/17): the nominal Dahl model driven by the play-filtered measurement."""
        x_f, dxf = play(x_f, meas, w, min_step)
        s_dir = turn(dxf, s_dir)
        f_hat = dahl(f_hat, dxf, sh_over_fch, f_c_hat)
        e = ref - meas
        gain = (sigma_hat * fmax(one - s_dir * f_hat * inv_fch, zero) + kp) * inv_tau
        integral = integral + dt * gain * e
        u = kp * e + kd_over_dt * (e - prev_e) + integral
        return u, integral, e, x_f, s_dir, f_hat

    @dec
    def pid(integral, prev_e, ref, meas, dt, kp, kd_over_dt, ki):
        e = ref - meas
        integral = integral + dt * ki * e
        u = kp * e + kd_over_dt * (e - prev_e) + integral
        return u, integral, e

    @dec
    def saturate(u, ff, acc_k, lim):
        return fmin(fmax(u + ff * acc_k, -lim), lim)

    @dec
    def metrics(peak, filt, m_dir, n_rev, settling, direction, meas, rev_w, rev_min):
        """Peak overshoot and reversals of the play-filtered measurement after the profile end."""
        peak = sel(settling, fmax(peak, direction * meas), peak)
        filt, step = play(filt, meas, rev_w, rev_min)
        new_dir = turn(step, m_dir)
        flipped = settling & (m_dir != zero) & (new_dir != m_dir)
        return peak, filt, new_dir, n_rev + sel(flipped, one, zero)

    @dec
    def band(last, k, settling, abs_e, tol):
        """The last post-profile sample outside the band ±tol."""
        return sel(settling & (abs_e > tol), k, last)

    return dict(exp_neg=exp_neg, dahl=dahl, play=play, measure=measure, plant_substep=plant_substep, niasa=niasa,
                pid=pid, saturate=saturate, metrics=metrics, band=band, sel=sel)


# The per-lane parameter rows the kernel reads (one row per name, one column per trial).
PARAM_ROWS = ("x0", "f0", "integral0", "f_hat0", "s_dir0", "mass", "viscous", "force_limit", "q", "phase", "distance",
              "ff_mass", "sigma", "f_c", "kp", "kd", "ki", "tau_d", "sigma_hat", "f_c_hat", "play_w", "play_min", "k_end")
globals().update({f"ROW_{n.upper()}": i for i, n in enumerate(PARAM_ROWS)})  # row indices, Numba constants


# The float slots of a lane group's memory: state, then loop invariants; each slot holds ``lanes``
# numbers.  One array with compile-time offsets (slot · lanes + lane) rather than one array per
# variable, and integers (sample indices, counts: exact in either precision) stored as floats: LLVM
# then proves the lane loop free of aliasing and vectorises it (with 12 or more separate arrays it
# needs too many run-time alias checks and gives up; with a second, integer array its check fails at
# run time and the scalar loop runs: both measured).
SLOTS = ("x", "v", "fr", "integral", "prev_e", "x_f", "s_dir", "f_hat", "peak", "filt", "m_dir", "abs_e",
         "kick", "b", "inv_damp", "sig_fc", "f_c", "q", "inv_q", "phase", "dist", "direction", "acc_gain", "lim", "kp",
         "kd_dt", "ki", "w", "w_min", "sh", "sh_fch", "fch", "inv_fch", "inv_tau", "rev_w", "rev_min", "k_end", "n_rev", "u")


def _make_kernel(dtype: Any, controller: str, lanes: int, substeps: int, contract: bool = True, python: bool = False):
    c = _Const(dtype)
    F = _make_scalar_functions(c, _plain_lib(c) if python else None)
    measure, plant_substep, metrics_fn, band = F["measure"], F["plant_substep"], F["metrics"], F["band"]
    niasa_fn, pid_fn, saturate = F["niasa"], F["pid"], F["saturate"]
    is_niasa = controller == "niasa"
    L = lanes
    f = c.f
    two_pi, half, one, zero = f(2.0 * math.pi), f(0.5), f(1.0), f(0.0)
    min_counts, tiny = f(MIN_STEP_COUNTS), f(1e-12)
    n_slots = len(SLOTS)
    (o_x, o_v, o_fr, o_int, o_pe, o_xf, o_sd, o_fh, o_pk, o_fi, o_md, o_ae, o_kick, o_b, o_idmp, o_sfc, o_fc, o_q, o_iq,
     o_ph, o_d, o_dir, o_acc, o_lim, o_kp, o_kd, o_ki, o_w, o_wm, o_sh, o_shf, o_fch, o_ifch, o_itau, o_rw,
     o_rm, o_kend, o_rev, o_u) = (i * L for i in range(n_slots))
    o_last = n_slots * L  # then one slot per band: its last sample outside

    jit = (lambda fn: fn) if python else njit(nogil=True, fastmath={"contract"} if contract else False,
                                               error_model="numpy", boundscheck=False)

    @jit
    def kernel(P, tol, rem, acc_shape, dt, duration, n_steps, g0, g1, out_last, out_x, out_e, out_peak, out_rev):
        K = tol.shape[0]
        h = dt / f(substeps)
        inv_dt = one / dt
        S = np.empty((n_slots + K) * L, P.dtype)
        for g in range(g0, g1):
            lo = g * L
            for j in range(L):
                t = lo + j
                S[o_kick + j] = half * h / P[ROW_MASS, t]
                S[o_b + j] = P[ROW_VISCOUS, t]
                S[o_idmp + j] = one / (one + S[o_kick + j] * S[o_b + j])
                S[o_fc + j] = P[ROW_F_C, t]
                S[o_sfc + j] = P[ROW_SIGMA, t] / S[o_fc + j]
                q = P[ROW_Q, t]
                S[o_q + j] = q
                S[o_iq + j] = one / (q if q > zero else one)
                S[o_ph + j] = P[ROW_PHASE, t]
                d = P[ROW_DISTANCE, t]
                S[o_d + j] = d
                S[o_dir + j] = np.sign(d)
                S[o_acc + j] = P[ROW_FF_MASS, t] * (two_pi * d / (duration * duration))
                S[o_lim + j] = P[ROW_FORCE_LIMIT, t]
                S[o_kp + j] = P[ROW_KP, t]
                S[o_kd + j] = P[ROW_KD, t] * inv_dt
                S[o_ki + j] = P[ROW_KI, t]
                S[o_w + j] = P[ROW_PLAY_W, t]
                S[o_wm + j] = P[ROW_PLAY_MIN, t]
                S[o_sh + j] = P[ROW_SIGMA_HAT, t]
                fch = P[ROW_F_C_HAT, t]
                S[o_fch + j] = fch
                S[o_shf + j] = P[ROW_SIGMA_HAT, t] / fch
                S[o_ifch + j] = one / fch
                S[o_itau + j] = one / P[ROW_TAU_D, t]
                S[o_rw + j] = f(2.0) * (q if q > zero else tiny)
                S[o_rm + j] = min_counts * q
                S[o_kend + j] = P[ROW_K_END, t]
                S[o_rev + j] = zero
                for i in range(K):
                    S[o_last + i * L + j] = -one
                x0 = P[ROW_X0, t]
                S[o_x + j] = x0
                S[o_v + j] = zero
                S[o_fr + j] = min(max(P[ROW_F0, t], -S[o_fc + j]), S[o_fc + j])
                y = measure(x0, q, S[o_iq + j], S[o_ph + j], q > zero)
                S[o_int + j] = P[ROW_INTEGRAL0, t]
                S[o_pe + j] = -d * rem[0] - y
                S[o_xf + j] = y
                S[o_sd + j] = P[ROW_S_DIR0, t]
                S[o_fh + j] = min(max(P[ROW_F_HAT0, t], -fch), fch)
                S[o_pk + j] = zero
                S[o_fi + j] = x0
                S[o_md + j] = zero
            for k in range(n_steps):
                r_k = rem[k]
                a_k = acc_shape[k]
                kf = f(k)
                for j in range(L):  # sample, control and metrics of L trials (each lane loop is vectorised by LLVM)
                    q = S[o_q + j]
                    y = measure(S[o_x + j], q, S[o_iq + j], S[o_ph + j], q > zero)
                    ref = -S[o_d + j] * r_k
                    if is_niasa:
                        u, integral, e, x_f, s_dir, f_hat = niasa_fn(
                            S[o_int + j], S[o_pe + j], S[o_xf + j], S[o_sd + j], S[o_fh + j], ref, y, dt, S[o_kp + j],
                            S[o_kd + j], S[o_w + j], S[o_wm + j], S[o_shf + j], S[o_fch + j], S[o_sh + j],
                            S[o_ifch + j], S[o_itau + j])
                        S[o_xf + j], S[o_sd + j], S[o_fh + j] = x_f, s_dir, f_hat
                    else:
                        u, integral, e = pid_fn(S[o_int + j], S[o_pe + j], ref, y, dt, S[o_kp + j], S[o_kd + j],
                                                S[o_ki + j])
                    S[o_int + j] = integral
                    S[o_pe + j] = e
                    S[o_ae + j] = abs(e)
                    S[o_u + j] = saturate(u, S[o_acc + j], a_k, S[o_lim + j])
                    settling = kf >= S[o_kend + j]
                    S[o_pk + j], S[o_fi + j], S[o_md + j], S[o_rev + j] = metrics_fn(
                        S[o_pk + j], S[o_fi + j], S[o_md + j], S[o_rev + j], settling, S[o_dir + j], y, S[o_rw + j],
                        S[o_rm + j])
                for _ in range(substeps):
                    for j in range(L):  # one plant substep of L trials
                        S[o_x + j], S[o_v + j], S[o_fr + j] = plant_substep(
                            S[o_x + j], S[o_v + j], S[o_fr + j], S[o_u + j], h, S[o_kick + j], S[o_b + j],
                            S[o_idmp + j], S[o_sfc + j], S[o_fc + j])
                for i in range(K):
                    tol_i = tol[i]
                    for j in range(L):
                        S[o_last + i * L + j] = band(S[o_last + i * L + j], kf, kf >= S[o_kend + j], S[o_ae + j], tol_i)
            for j in range(L):
                t = lo + j
                out_x[t] = S[o_x + j]
                out_e[t] = S[o_pe + j]
                out_peak[t] = S[o_pk + j]
                out_rev[t] = np.int32(S[o_rev + j])
                for i in range(K):
                    out_last[t, i] = np.int64(S[o_last + i * L + j])

    return kernel


_KERNELS: dict[tuple, Any] = {}


def kernel_for(dtype: Any, controller: str, lanes: int | None = None, substeps: int = 4, contract: bool = True,
               python: bool = False):
    """The compiled kernel for a precision and controller (compiled on first use, cached).

    ``contract=False``: without FMA contraction (every ``a·b + c`` a multiply and a rounded add, as
    XLA:CPU emits it), to measure what contraction is worth (``benchmarks/roofline.py --no-fma``).
    ``python=True``: the same kernel uncompiled (plain Python, no contraction; module docstring)."""
    if not python and not HAVE_NUMBA:
        raise ImportError("the compiled roofline kernel needs Numba (pip install -e '.[bench]'); python=True runs it uncompiled")
    dtype = np.dtype(dtype)
    lanes = lanes or 64  # 4 (float64) or 8 (float32) AVX-512 vectors: measured best of 16 ... 512
    key = (dtype.str, controller, lanes, substeps, contract and not python, python)
    if key not in _KERNELS:
        _KERNELS[key] = (_make_kernel(dtype, controller, lanes, substeps, contract, python), lanes)
    return _KERNELS[key]


def profile_table(n_steps: int, servo_period: float, duration: float, dtype: Any) -> tuple[np.ndarray, np.ndarray]:
    """Cycloid remaining distance p(1 − τ) and sin 2πτ (0 once the move has ended) per servo sample,
    in float64 (series for θ' = 2π(1 − τ) < 0.5 as in the engine), rounded to ``dtype``."""
    t = np.arange(n_steps) * servo_period
    tau = np.clip(t / duration, 0.0, 1.0)
    th = 2 * np.pi * (1.0 - tau)
    s = np.sin(2 * np.pi * tau)
    t2 = th * th
    series = th * t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0))))
    rem = np.where(th < 0.5, series, th + s) / (2 * np.pi)
    acc = np.where(t < duration, s, 0.0)
    return rem.astype(dtype), acc.astype(dtype)


def kernel_params(p: Any, controller: str, dtype: Any) -> tuple[np.ndarray, float, float]:
    """The kernel's parameter matrix [len(PARAM_ROWS), B] from a batched TrialParams of NumPy arrays."""
    st, fr, cp = p.stage, p.friction, p.controller
    dt = np.unique(np.asarray(p.servo_period, dtype=np.float64))
    T = np.unique(np.asarray(p.duration, dtype=np.float64))
    if len(dt) != 1 or len(T) != 1:
        raise ValueError("the roofline kernel tabulates the profile: every trial needs the same duration and servo period")
    niasa_ = controller == "niasa"
    B = np.shape(p.distance)[0]
    zeros = np.zeros(B)
    rows = {
        "x0": -p.distance, "f0": p.friction0, "integral0": p.integral0,
        "f_hat0": p.model_force0, "s_dir0": p.direction0, "mass": st.mass, "viscous": st.viscous,
        "force_limit": st.force_limit, "q": st.encoder_resolution, "phase": st.encoder_phase, "distance": p.distance,
        "ff_mass": p.ff_mass, "sigma": fr.sigma, "f_c": fr.f_c, "kp": cp.kp, "kd": cp.kd,
        "ki": zeros if niasa_ else cp.ki, "tau_d": cp.tau_d if niasa_ else zeros + 1.0,
        "sigma_hat": cp.sigma_hat if niasa_ else zeros, "f_c_hat": cp.f_c_hat if niasa_ else zeros + 1.0,
        "play_w": cp.play_half_width if niasa_ else zeros, "play_min": cp.play_min_step if niasa_ else zeros,
        "k_end": np.ceil(np.asarray(p.duration, np.float64) / np.asarray(p.servo_period, np.float64) - 1e-9),
    }
    P = np.stack([np.broadcast_to(np.asarray(rows[n], dtype=np.float64), (B,)) for n in PARAM_ROWS]).astype(dtype)
    return P, float(dt[0]), float(T[0])


def simulate_kernel(p: Any, tolerances: np.ndarray, n_steps: int, substeps: int, controller: str,
                    dtype: Any = np.float64, lanes: int | None = None, prepared: Any = None,
                    threads: int | None = None, contract: bool = True, python: bool = False) -> dict[str, np.ndarray]:
    """Simulate a batch of trials (``p``: batched TrialParams of NumPy arrays, as for
    :func:`niasa_jax.reference_numpy.simulate_numpy`) with the hand kernel.

    Returns ``settle_index`` [B, K], ``final_position``, ``final_error``, ``peak_overshoot`` and
    ``reversals`` [B].  ``prepared`` (from :func:`prepare`) skips the parameter packing (for timing).
    ``python=True`` runs the kernel uncompiled, on one thread (the GIL would serialise more).
    """
    fn, L = kernel_for(dtype, controller, lanes, substeps, contract, python)
    threads = 1 if python else threads or len(os.sched_getaffinity(0))
    if prepared is None:
        prepared = prepare(p, tolerances, n_steps, controller, dtype, L)
    P, tol, rem, acc, dt, T, B = prepared
    Bp = P.shape[1]
    K = tol.shape[0]
    out_last = np.empty((Bp, K), dtype=np.int64)
    out_x, out_e, out_peak = (np.empty(Bp, dtype=P.dtype) for _ in range(3))
    out_rev = np.empty(Bp, dtype=np.int32)
    groups = Bp // L
    bounds = np.linspace(0, groups, threads + 1).astype(int)
    args = (P, tol, rem, acc, P.dtype.type(dt), P.dtype.type(T), n_steps)
    outs = (out_last, out_x, out_e, out_peak, out_rev)
    with ThreadPoolExecutor(threads) as ex:  # the kernel releases the GIL: one thread per core
        list(ex.map(lambda i: fn(*args, bounds[i], bounds[i + 1], *outs), range(threads)))
    k_end = np.ceil(T / dt - 1e-9).astype(np.int64)
    last = out_last[:B]
    settled = (last < n_steps - 1) & (k_end < n_steps)
    first_inside = np.maximum(last + 1, k_end)
    return {"settle_index": np.where(settled, first_inside, n_steps), "final_position": out_x[:B], "final_error": out_e[:B],
            "peak_overshoot": out_peak[:B], "reversals": out_rev[:B]}


def prepare(p: Any, tolerances: np.ndarray, n_steps: int, controller: str, dtype: Any, lanes: int):
    """Pack parameters (padded to whole lane groups), tolerances and the profile table for the kernel."""
    P, dt, T = kernel_params(p, controller, dtype)
    B = P.shape[1]
    pad = -B % lanes
    if pad:
        P = np.concatenate([P, np.repeat(P[:, -1:], pad, axis=1)], axis=1)
    rem, acc = profile_table(n_steps, dt, T, dtype)
    return np.ascontiguousarray(P), np.asarray(tolerances, dtype=dtype), rem, acc, dt, T, B


# ----------------------------------------------------------------------------------------------
# Counting the operations of a trial-step


class _Counted:
    """A float that counts the arithmetic done with it into ``_Counted.ops`` (for :func:`count_ops`)."""

    ops: dict[str, int] = {}

    def __init__(self, value: float):
        self.v = float(value)

    @staticmethod
    def val(o: Any) -> float:
        return o.v if isinstance(o, _Counted) else float(o)

    @classmethod
    def tick(cls, kind: str, n: int = 1) -> None:
        cls.ops[kind] = cls.ops.get(kind, 0) + n

    def _op(self, kind: str, value: float) -> "_Counted":
        self.tick(kind)
        return _Counted(value)

    def __add__(self, o): return self._op("add", self.v + self.val(o))  # noqa: E704
    __radd__ = __add__
    def __sub__(self, o): return self._op("add", self.v - self.val(o))  # noqa: E704
    def __rsub__(self, o): return self._op("add", self.val(o) - self.v)  # noqa: E704
    def __mul__(self, o): return self._op("mul", self.v * self.val(o))  # noqa: E704
    __rmul__ = __mul__
    def __truediv__(self, o): return self._op("div", self.v / self.val(o))  # noqa: E704
    def __neg__(self): return self._op("neg", -self.v)  # noqa: E704
    def __abs__(self): return self._op("abs", abs(self.v))  # noqa: E704

    def _cmp(self, r: bool) -> bool:
        self.tick("compare")
        return r

    def __lt__(self, o): return self._cmp(self.v < self.val(o))  # noqa: E704
    def __gt__(self, o): return self._cmp(self.v > self.val(o))  # noqa: E704
    def __ge__(self, o): return self._cmp(self.v >= self.val(o))  # noqa: E704
    def __ne__(self, o): return self._cmp(self.v != self.val(o))  # noqa: E704
    def __eq__(self, o): return self._cmp(self.v == self.val(o))  # noqa: E704
    __hash__ = None  # type: ignore[assignment]


class _CountedBool:
    """A flag whose ``&`` counts as one logic operation."""

    def __init__(self, b: bool):
        self.b = bool(b)

    def __and__(self, o):
        _Counted.tick("logic")
        return _CountedBool(self.b and (o.b if isinstance(o, _CountedBool) else bool(o)))

    def __bool__(self):
        return self.b


def _counting_lib() -> dict[str, Any]:
    X = _Counted

    def sel(cond, a, b):
        X.tick("select")
        return a if cond else b

    def fmin(a, b):
        X.tick("select")
        return a if X.val(a) <= X.val(b) else b

    def fmax(a, b):
        X.tick("select")
        return a if X.val(a) >= X.val(b) else b

    def rint(a):
        X.tick("round")
        return X(np.rint(X.val(a)))

    def scale(n):  # 2^n built in the exponent bits: one integer add and one shift
        X.tick("int", 2)
        return 2.0 ** X.val(n)

    def exp_call():
        X.tick("exp")

    return dict(sel=sel, fmin=fmin, fmax=fmax, rint=rint, scale=scale, exp_call=exp_call)


def count_ops(controller: str, n_bands: int = 6, substeps: int = 4, dtype: Any = np.float64) -> dict[str, int]:
    """Operations of one trial-step of the kernel, counted by running its scalar code in Python.

    Counts ``add`` (incl. subtract), ``mul``, ``div``, ``neg``, ``abs``, ``compare``, ``select``
    (incl. min/max), ``logic``, ``round``, ``int`` and ``exp`` (calls; their arithmetic is in the
    other counts too), plus ``flops`` = add + mul + div (an FMA is 2) and ``flops_per_exp``.  Loop
    invariants (set once per trial) are not counted; the sample is one of the settling phase, where
    every metric is live, with the default study's numbers.
    """
    c = _Const(dtype)
    F = _make_scalar_functions(c, _counting_lib())
    X = _Counted
    _Counted.ops = {}
    T = _CountedBool(True)
    # one trial-step, in the kernel's order, on numbers of the default study
    y = F["measure"](X(1e-9), X(61e-12), X(1 / 61e-12), X(0.3), T)
    ref = -X(5e-3) * X(0.0)
    if controller == "niasa":
        u, _, e, *_ = F["niasa"](X(0.1), X(1e-9), X(1e-9), X(1.0), X(0.1), ref, y, X(1.25e-4), X(8e5), X(6.8e6),
                                 X(1.22e-10), X(6.1e-13), X(6.6e6), X(0.6), X(4e6), X(1 / 0.6), X(100.0))
    else:
        u, _, e = F["pid"](X(0.1), X(1e-9), ref, y, X(1.25e-4), X(8e5), X(6.8e6), X(6e7))
    u = F["saturate"](u, X(1.8), X(0.0), X(20.0))
    X.tick("compare")  # settling = k >= k_end
    F["metrics"](X(0.0), X(1e-9), X(1.0), 0, T, X(1.0), y, X(1.22e-10), X(6.1e-13))
    x, v, fr = X(1e-9), X(1e-6), X(0.1)
    for _ in range(substeps):
        x, v, fr = F["plant_substep"](x, v, fr, u, X(3.1e-5), X(8.7e-6), X(0.0), X(1.0), X(1.3e7), X(0.62))
    abs_e = abs(e)
    for _ in range(n_bands):
        F["band"](0, 1, T, abs_e, X(3e-9))
    ops = dict(_Counted.ops)
    _Counted.ops = {}
    ops["flops"] = ops.get("add", 0) + ops.get("mul", 0) + ops.get("div", 0)
    F["exp_neg"](X(0.5))
    one = _Counted.ops
    ops["flops_per_exp"] = one.get("add", 0) + one.get("mul", 0) + one.get("div", 0)
    _Counted.ops = {}
    return ops


# ----------------------------------------------------------------------------------------------
# The machine's floating-point peak


def _make_fma_loop(dtype: Any, lanes: int, chains: int):
    f = np.dtype(dtype).type
    b, cst = f(0.999999), f(1e-7)
    n = lanes * chains

    @njit(nogil=True, fastmath={"contract"}, error_model="numpy")
    def fma_loop(acc, iters):
        for _ in range(iters):
            for j in range(n):  # `chains` independent vectors of `lanes`: hides the FMA latency
                acc[j] = acc[j] * b + cst
        return acc.sum()

    return fma_loop


def peak_flops(dtype: Any = np.float64, seconds: float = 0.5, repeats: int = 5) -> float:
    """Measured multiply-add peak of one core [flop/s] in ``dtype`` (an FMA counts 2): independent
    ``a·b + c`` chains on 512-bit vectors (the widest the CPU has, see :func:`_prefer_wide_vectors`),
    the best of ``repeats`` timings of about ``seconds`` each.  One thread: on a shared machine the
    best single-core timing is the one least disturbed; the machine's peak is this times its cores."""
    import time

    lanes = 64 // np.dtype(dtype).itemsize
    chains = 12
    fn = _make_fma_loop(dtype, lanes, chains)
    acc = np.ones(lanes * chains, dtype=dtype)
    fn(acc, 10)
    iters = 1000
    while True:  # size the loop to the requested time
        t0 = time.perf_counter()
        fn(acc, iters)
        t = time.perf_counter() - t0
        if t > 0.05:
            iters = max(1, int(iters * seconds / t))
            break
        iters *= 4
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(acc, iters)
        best = max(best, 2.0 * lanes * chains * iters / (time.perf_counter() - t0))
    return best


def numba_version() -> str:
    import numba

    return numba.__version__
