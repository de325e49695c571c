r"""Differentiable prediction of the logged motor force from the logged trajectory.

The stage obeys $m\ddot x = u - F_r - b\dot x$ (the plant of ``niasa_jax.simulate``).  The
acceleration is estimated by a second difference of the (low-passed) position, and a second
difference does not see $\ddot x(t_k)$: it sees the acceleration averaged with a triangle of half-width
$T$ around $t_k$ (exactly, for any $x(t)$):

$$\frac{x_{k+1} - 2x_k + x_{k-1}}{T^2} = \int \Lambda(t - t_k)\,\ddot x(t)\,dt,\qquad
\Lambda(s) = \frac{(T - |s|)^+}{T^2}.$$

So the model predicts the same triangle average of each force (``docs/identification.md``):

$$Z[u]_k = m\,\hat a_k + b\,\hat v_k + N[F_r]_k + u_0 .$$

* **Force timing** (metadata ``stage.force_timing``, :data:`FORCE_TIMINGS`): ``"zoh"`` — the
  logged $u_k$ is held from $t_k$ to $t_{k+1}$, as a digital servo does, and the triangle average
  is exactly $Z[u]_k = (u_{k-1} + u_k)/2$; ``"sampled"`` — $u_k$ is an instantaneous sample of a
  smooth force (a force sensor), $Z = N$ below.
* **Smooth signals** (the friction force, a sampled force): $N[F]_k = F_k + c\,(F_{k+1} - 2F_k +
  F_{k-1})$ with $c = 1/12$, the triangle average of a signal that is cubic between samples
  (Numerov's weights (1, 10, 1)/12).

$F_r$ is the friction force (Dahl, eq. 2 of the paper, shape factor $i = 1$ by default, or any
rate-independent model of ``niasa_jax.friction``) driven by the position, updated exactly along
each monotone branch (eqs. 20–23: a new branch starts at every reversal of the data).

Two host-side choices (measured in ``docs/identification.md``):

* **Dahl drive.**  The quantised encoder chatters by a count back and forth while the stage dwells;
  every flip is a reversal of the Dahl model, and a train of them relaxes the model force towards
  zero ($F \to F e^{-2a}$ per flip pair, $a = \sigma q/F_C$) although the contact does not move.
  Three remedies were measured on simulated logs (``docs/identification.md``): the raw encoder
  (``drive="raw"``), a play operator of one count on it (``"play"``) and the zero-phase low-passed
  position used for the derivatives (``"smooth"``, the default).  The low-pass removes the
  one-count flips (they are at the top of the spectrum) and, unlike the play operator, does not
  delay the drive; a play operator can still be put on top (``"smooth_play"``).
* **Drive bandwidth.**  The smooth drive has its own low-pass cutoff, chosen per log by the fit
  (``identification.api.fit_with_drive``: 1, 1.5, 2 and 8/3 × the derivative cutoff, widened while
  the squared force residual falls, the least kept).  The Dahl state forgets a part of its force at every reversal,
  however small, so motion that a low-pass removes from the drive is friction the model misses: an
  unlogged random force that keeps the stage vibrating while it dwells (hundreds of pm at the
  pre-rolling resonance) relaxes the plant's friction force cycle by cycle, and a drive low-passed
  at the derivative cutoff, which drops most of that motion, biased σ by +6.7 % (issue 10, case 3).
  A wider drive keeps it, but on a stage that dwells still it lets the encoder's one-count chatter
  back in (σ −2 … −15 % at 0.3–0.49 fs); the residual tells the two apart.
* **Velocity and acceleration.** Zero-phase Butterworth low-pass (4th order, the exact gain of
  ``filtfilt``, default cutoff 0.15 × sample rate) of the position within each contiguous segment,
  then central differences $\hat v_k = (x_{k+1} - x_{k-1})/2T$, $\hat a_k = (x_{k+1} - 2x_k +
  x_{k-1})/T^2$.  The first and last ``edge`` samples of a segment (filter transients) get zero
  weight, so nothing is differenced across a gap.

Units: σ [N/m], F_C [N], m [kg], b [N·s/m], offset $u_0$ [N], x [m], t [s].  The jitted core
(:func:`predict_force`, :func:`residuals`, :func:`loss`) is written for one log; batches of logs are
padded to a common length (weight 0, increment 0) and vmapped by :mod:`identification.fit`.
"""

from __future__ import annotations

import math
from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.models.friction import Dahl
from niasa_jax.models.friction.dahl import dahl_step

from . import store
from .intervals import move_blocks

Array = jax.Array

FORCE_TIMINGS = ("zoh", "sampled")
DEFAULT_CUTOFF_FRACTION = 0.15  # low-pass cutoff / sample rate (chosen by measurement, docs/identification.md)
SMOOTH_C = 1.0 / 12.0  # N[F] = F + c ΔΔF: the triangle average of a signal cubic between samples

PARAM_NAMES = ("sigma", "f_c", "mass", "viscous", "offset")
PARAM_UNITS = {"sigma": "N/m", "f_c": "N", "mass": "kg", "viscous": "N*s/m", "offset": "N"}


class ModelParams(NamedTuple):
    """Physical parameters of the nominal model (natural units, scalars or batched)."""

    sigma: Array  # initial contact stiffness σ [N/m]
    f_c: Array  # Coulomb level F_C [N]
    mass: Array  # moving mass m [kg]
    viscous: Array  # viscous coefficient b [N·s/m]
    offset: Array  # constant force offset u_0 [N]


class Trajectory(NamedTuple):
    """One log prepared for the fit; all fields float64, shape (n,) (n padded in a batch).

    The Dahl state is driven by ``dx``; the residual at sample k is
    ``force[k] - predict(k)``, weighted by ``weight[k]`` (0: padding, filter edges, gaps).
    ``force`` is the triangle average Z[u] of the logged force for its timing (module docstring).
    """

    dx: Array  # increments of the play-filtered position [m], dx[0] = 0
    branch: Array  # int, index of the monotone branch each sample belongs to, shape (n,)
    disp: Array  # displacement from the start of the sample's branch [m], shape (n,)
    branch_dx: Array  # displacement from one branch start to the next [m], shape (B,), [0] = 0
    velocity: Array  # filtered velocity ẋ [m/s]
    acceleration: Array  # filtered acceleration ẍ [m/s²]
    force: Array  # triangle average of the logged motor force, Z[u] [N]
    weight: Array  # residual weight, 0 or 1 [-]
    smooth_c: Array  # shape (): c of N[F] = F + c ΔΔF, 1/12 (1/(12 k²) after decimation by k) [-]
    #: bool (B,): the friction state restarts at ``init(force0)`` at these branch starts (each log's
    #: first branch in :func:`concatenate`); None: never (one log: every program as without it)
    branch_reset: Array | None = None


class Prepared(NamedTuple):
    """Host-side view of a prepared log (NumPy), with the signals the report needs."""

    traj: Trajectory  # NumPy arrays of the fields of :class:`Trajectory`
    t: np.ndarray  # sample times [s]
    position: np.ndarray  # encoder position [m]
    drive: np.ndarray  # play-filtered position driving the Dahl model [m]
    sample_rate_hz: float
    quantum_m: float  # encoder resolution used for the play operator [m]
    cutoff_hz: float
    force_timing: str = "zoh"  # FORCE_TIMINGS: how the logged force relates to what the plant got
    raw_force: np.ndarray | None = None  # the logged force itself [N]
    blocks: np.ndarray | None = None  # int, the move each sample belongs to (intervals.move_blocks)
    drive_mode: str = "smooth"  # what drives the friction state (prepare's ``drive``)
    drive_cutoff_hz: float | None = None  # low-pass cutoff of a smooth drive [Hz] (None: no low-pass)


# ----------------------------------------------------------------------------------------------
# jitted core (one log)


def dahl_force(dx: Array, sigma: Array, f_c: Array, force0: Array | float = 0.0) -> Array:
    """Dahl friction force [N] after each increment ``dx`` [m] (one ``lax.scan``, exact branches).

    ``F_k = dahl_step(F_{k-1}, dx_k, σ, F_C)``, ``F_{-1} = force0``; zero increments (padding, a
    play operator at rest) leave the force unchanged.
    """

    def body(f, d):
        f = dahl_step(f, d, sigma, f_c)
        return f, f

    f0 = jnp.asarray(force0, dtype=jnp.result_type(dx, sigma))
    _, out = jax.lax.scan(body, f0, dx)
    return out


def friction_branches(model, fparams, branch_dx: Array, branch: Array, disp: Array, force0: Array | float = 0.0,
                      reset: Array | None = None) -> Array:
    """Friction force [N] at every sample of a rate-independent ``niasa_jax.friction`` model,
    computed branch by branch (eqs. 20–23 for Dahl).

    Within a monotone branch the model's exact update is closed-form in the displacement from the
    branch start (Dahl: $F = sF_C - (sF_C - F_b)e^{-\\sigma|x - x_b|/F_C}$), and each branch starts
    with the state at the previous reversal.  So one ``lax.scan`` over the B branches gives the
    start states, and every sample follows elementwise from its branch's start.  On the CPU this
    is ~20× faster than the per-sample scan (a 1,000,000-sample log has a few thousand branches),
    and equal to it to rounding (tested).  ``model.update`` must be exact for a whole monotone
    displacement and ignore ``dt`` (Dahl, Dahl with shape factor, Maxwell-slip).  ``reset``: as
    :func:`branch_starts`.
    """

    starts = branch_starts(model, fparams, branch_dx, force0, reset)
    z = model.update(fparams, jax.tree.map(lambda a: a[branch], starts), disp, 1.0)
    return model.force(fparams, z)


def branch_starts(model, fparams, branch_dx: Array, force0: Array | float = 0.0, reset: Array | None = None):
    """The friction state at each branch start (one ``lax.scan`` over the branches), shape (B, ...).

    ``reset`` (bool (B,), :attr:`Trajectory.branch_reset`): where set, the state carried into the
    branch is replaced by ``init(force0)`` before its increment (a pooled log's junction: each log
    from force 0, as the pooled fit runs it); None: the one scan as always."""
    f0 = jnp.asarray(force0, dtype=jnp.result_type(branch_dx, *jax.tree.leaves(fparams)))
    z0 = model.init(fparams, f0)
    if reset is None:
        def body(z, d):
            z = model.update(fparams, z, d, 1.0)
            return z, z

        _, starts = jax.lax.scan(body, z0, branch_dx)
        return starts

    def body_reset(z, dr):
        d, r = dr
        z = jax.tree.map(lambda a, b: jnp.where(r, a, b), z0, z)
        z = model.update(fparams, z, d, 1.0)
        return z, z

    _, starts = jax.lax.scan(body_reset, z0, (branch_dx, reset))
    return starts


def dahl_force_branches(branch_dx: Array, branch: Array, disp: Array, sigma: Array, f_c: Array,
                        force0: Array | float = 0.0) -> Array:
    """The same forces as :func:`dahl_force` (Dahl, i = 1), by :func:`friction_branches`."""
    return friction_branches(Dahl(), Dahl.params(sigma, f_c), branch_dx, branch, disp, force0)


def smooth_average(f: Array, c: Array) -> Array:
    """N[f]_k = f_k + c (f_{k+1} − 2 f_k + f_{k−1}): the triangle average of a smooth signal
    (module docstring); the two end samples are returned unchanged."""
    inner = f[1:-1] + c * (f[2:] - 2.0 * f[1:-1] + f[:-2])
    return jnp.concatenate([f[:1], inner, f[-1:]])


def predict_force(params: ModelParams, traj: Trajectory, friction=Dahl()) -> Array:
    """Predicted triangle-averaged motor force $m\\hat a + b\\hat v + N[F_r] + u_0$ [N], shape (n,)."""
    fr = friction_branches(friction, friction.params(params.sigma, params.f_c), traj.branch_dx, traj.branch, traj.disp,
                           reset=traj.branch_reset)
    return params.mass * traj.acceleration + params.viscous * traj.velocity + smooth_average(fr, traj.smooth_c) + params.offset


def residuals(params: ModelParams, traj: Trajectory) -> Array:
    """Weighted force residuals ``weight·(force − predicted)`` [N], shape (n,)."""
    return traj.weight * (traj.force - predict_force(params, traj))


def loss(params: ModelParams, traj: Trajectory) -> Array:
    """Mean squared force residual over the weighted samples [N²]."""
    r = residuals(params, traj)
    return jnp.sum(r * r) / jnp.maximum(jnp.sum(traj.weight), 1.0)


# ----------------------------------------------------------------------------------------------
# host-side preparation


@jax.jit
def _play(x: Array, h: Array) -> Array:
    def body(y, xi):
        y = jnp.clip(y, xi - h, xi + h)
        return y, y

    _, out = jax.lax.scan(body, x[0], x)
    return out


def play_operator(position: np.ndarray, half_width: float) -> np.ndarray:
    """Play (backlash) operator: output follows the input only when it is more than
    ``half_width`` [m] away, ``y_k = clip(y_{k-1}, x_k − h, x_k + h)``, ``y_0 = x_0``."""
    x = np.asarray(position, np.float64)
    if half_width <= 0 or x.size == 0:
        return store.copy(x)
    if x.size > PLAY_BLOCK:
        return _play_blocked(x, float(half_width))
    # work relative to the first sample: absolute positions of 0.1 m keep only ~1e-17 m resolution
    return x[0] + np.asarray(_play(jax.numpy.asarray(x - x[0]), jax.numpy.asarray(float(half_width))))


#: samples per block of :func:`play_operator` on a long position
PLAY_BLOCK = 1 << 16


@jax.jit
def _play_from(y0: Array, x: Array, h: Array) -> Array:
    def body(y, xi):
        y = jnp.clip(y, xi - h, xi + h)
        return y, y

    _, out = jax.lax.scan(body, y0, x)
    return out


def _play_blocked(x: np.ndarray, h: float) -> np.ndarray:
    """:func:`play_operator` a block of :data:`PLAY_BLOCK` samples at a time, the output carried
    across block edges (the same clips of the same numbers, so the same bits); the last block is
    padded with its last sample (its outputs beyond the log dropped)."""
    from niasa_jax.engine import program_cache

    n, B = x.size, PLAY_BLOCK
    out = store.empty(n)
    # the carry and the half-width as float64 device scalars (device_put: no copying or slicing
    # program of their own; one compiled block program, stored: program_cache.call)
    y = jax.device_put(np.float64(0.0))  # relative to x[0], as the one scan starts (y_0 = x_0 − x_0)
    hj = jax.device_put(np.float64(h))
    for a in range(0, n, B):
        seg = x[a:a + B] - x[0]
        m = seg.size
        if m < B:
            seg = np.concatenate([seg, np.full(B - m, seg[-1])])
        yb = np.asarray(program_cache.call(_play_from, "play_from", None, y, jax.device_put(seg), hj))
        y = jax.device_put(yb[m - 1])
        np.add(x[0], yb[:m], out=out[a:a + m])
        store.release()
    return out


def zero_phase_butterworth_gain(n: int, fs: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """|H|² of a digital Butterworth low-pass (bilinear transform) on the rFFT grid of n samples.

    This is the exact frequency response of ``filtfilt`` with ``butter(order, cutoff)``: forward and
    backward passes multiply the gain squared and cancel the phase.
    """
    w = np.pi * np.fft.rfftfreq(n, d=1.0) * 2.0  # rad/sample, 0..π
    wc = 2.0 * np.pi * cutoff_hz / fs
    with np.errstate(over="ignore", divide="ignore"):
        ratio = np.tan(w / 2.0) / np.tan(wc / 2.0)
        return 1.0 / (1.0 + ratio ** (2 * order))


#: samples of a low-passed signal formed per transform beyond which :func:`lowpass` works in blocks
LOWPASS_BLOCK = 1 << 16


def lowpass(x: np.ndarray, fs: float, cutoff_hz: float, *, offset: float = 0.0, block: int | None = None) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass of ``x − offset``, done in the frequency domain with NumPy.

    Same gain as ``scipy.signal.filtfilt(*butter(4, fc))`` (tested against it: interior samples
    agree to ~1e-9 of the signal's range); the ends are handled by odd (point-symmetric) extension
    over a few filter time constants, like filtfilt's padding.  No scipy at run time.

    A signal longer than ``block`` (default :data:`LOWPASS_BLOCK`) is filtered ``block`` output
    samples at a time (:func:`_lowpass_blocked`: memory of a block, not of the signal's
    transforms); a shorter one in one transform, as always (bit for bit).
    """
    x = np.asarray(x, np.float64)
    if cutoff_hz >= 0.5 * fs or x.size < 16:
        return x - offset if offset else x.copy()
    block = LOWPASS_BLOCK if block is None else int(block)
    if x.size > block:
        return _lowpass_blocked(x, fs, cutoff_hz, offset, block)
    if offset:
        x = x - offset
    pad = int(min(x.size - 1, max(15, 8 * fs / cutoff_hz)))
    left = 2.0 * x[0] - x[pad:0:-1]
    right = 2.0 * x[-1] - x[-2:-pad - 2:-1]
    ext = np.concatenate([left, x, right])
    n = ext.size
    nfft = 1 << int(np.ceil(np.log2(n)))  # fast sizes; the tail of zeros is beyond the padding
    # remove the linear trend across the extension so the circular wrap adds no step
    ramp = ext[0] + (ext[-1] - ext[0]) * np.arange(n) / (n - 1)
    ext -= ramp  # in place, here and below: the same operations without a second log-length copy each
    spec = np.fft.rfft(ext, nfft)
    del ext
    spec *= zero_phase_butterworth_gain(nfft, fs, cutoff_hz)
    y = np.fft.irfft(spec, nfft)[:n]
    del spec
    y += ramp
    return y[pad:pad + x.size]


def lowpass_overlap(fs: float, cutoff_hz: float) -> int:
    r"""Samples either side of a block that :func:`_lowpass_blocked` transforms with it: beyond it
    the filter's impulse response (|H|² of the digital 4th-order Butterworth) has fallen below
    $e^{-40}$ (4e-18) of its peak; its slowest pole $z_k = (1 + s_k/2)/(1 - s_k/2)$ (bilinear
    transform of the analog poles $s_k = \omega_c e^{i(\pi/2 + (2k+1)\pi/8)}$, $\omega_c = 2\tan(\pi f_c/f_s)$)
    decays as $|z_k|^k$."""
    wc = 2.0 * math.tan(math.pi * min(cutoff_hz / fs, 0.4999))
    s = wc * np.exp(1j * (0.5 * np.pi + (2 * np.arange(4) + 1) * np.pi / 8.0))
    decay = -math.log(float(np.max(np.abs((1.0 + s / 2.0) / (1.0 - s / 2.0)))))
    return int(math.ceil(40.0 / max(decay, 1e-6))) + 16


def _lowpass_blocked(x: np.ndarray, fs: float, cutoff_hz: float, offset: float, block: int) -> np.ndarray:
    """:func:`lowpass_blocks` gathered into one array (disk-backed for a long log)."""
    y = store.empty(x.size)
    for s, e, out in lowpass_blocks(x, fs, cutoff_hz, offset=offset, block=block):
        y[s:e] = out
        store.release()
    return y


def lowpass_blocks(x: np.ndarray, fs: float, cutoff_hz: float, *, offset: float = 0.0,
                   block: int | None = None) -> Iterator[tuple[int, int, np.ndarray]]:
    """:func:`lowpass` of a long signal, ``block`` output samples at a time: each block is
    transformed with :func:`lowpass_overlap` samples of the (oddly extended) signal either side,
    the extended signal's linear trend removed as the one transform removes it, and only its own
    samples kept (the wrap-around of its transform falls in the overlap).  Equal to the
    one-transform result to rounding (the overlap's truncation is below 4e-18 of the signal;
    tested)."""
    block = LOWPASS_BLOCK if block is None else int(block)
    n = x.size
    pad = int(min(n - 1, max(15, 8 * fs / cutoff_hz)))
    ov = lowpass_overlap(fs, cutoff_hz)
    nfft = 1 << int(np.ceil(np.log2(block + 2 * ov)))
    gain = zero_phase_butterworth_gain(nfft, fs, cutoff_hz)
    x0, x1 = float(x[0]) - offset, float(x[-1]) - offset

    def ext(a: int, b: int) -> np.ndarray:  # samples a..b-1 of the extended signal, in the signal's index (−pad … n + pad)
        parts = []
        if a < 0:  # left extension: 2 x[0] − x[−k]
            k = np.arange(a, min(b, 0))
            parts.append(2.0 * x0 - (x[-k] - offset))
        lo, hi = max(a, 0), min(b, n)
        if hi > lo:
            parts.append(x[lo:hi] - offset)
        if b > n:  # right extension: 2 x[n−1] − x[2(n−1) − k]
            k = np.arange(max(a, n), b)
            parts.append(2.0 * x1 - (x[2 * (n - 1) - k] - offset))
        return np.concatenate(parts)

    total = n + 2 * pad  # the extended signal's length; its linear trend end to end, as the one transform removes it
    e0, e1 = float(ext(-pad, 1 - pad)[0]), float(ext(n + pad - 1, n + pad)[0])
    for s in range(0, n, block):
        e = min(s + block, n)
        a, b = max(s - ov, -pad), min(e + ov, n + pad)
        seg = ext(a, b)
        m = seg.size
        ramp = e0 + (e1 - e0) * np.arange(a + pad, b + pad) / (total - 1)
        seg -= ramp
        spec = np.fft.rfft(seg, nfft)
        spec *= gain
        out = np.fft.irfft(spec, nfft)[:m]
        out += ramp
        yield s, e, out[s - a:e - a]
        store.release()  # a disk-backed signal's pages of this block (identification.store)


def prepare(t: np.ndarray, position: np.ndarray, force: np.ndarray, *, segments=None, sample_rate_hz: float | None = None,
            cutoff_hz: float | None = None, quantum_m: float | None = None, play_counts: float = 1.0,
            edge: int | None = None, drive: str = "smooth", force_timing: str = "zoh",
            command: np.ndarray | None = None, drive_cutoff_hz: float | None = None, memo: dict | None = None) -> Prepared:
    """Turn a log's arrays into a :class:`Trajectory` (host side, NumPy/SciPy).

    Args:
        t, position, force: sample times [s], encoder position [m], motor force [N].
        segments: contiguous ``(start, stop)`` ranges (a gap splits the log); default one segment.
        sample_rate_hz: nominal rate [Hz]; default 1 / median step.
        cutoff_hz: low-pass cutoff for ẋ, ẍ [Hz]; default ``DEFAULT_CUTOFF_FRACTION`` (0.15) × rate.
        quantum_m: encoder resolution [m]; default the smallest step between distinct positions.
        play_counts: play half-width in encoder counts (``drive="play"`` or ``"smooth_play"``).
        edge: samples at each segment end with zero weight; default 2 × rate / cutoff.
        drive: what drives the Dahl state: ``"smooth"`` (default: the low-passed position),
            ``"play"`` (play operator on the encoder), ``"smooth_play"`` (play on the low-passed
            position) or ``"raw"`` (the encoder itself); see ``docs/identification.md``.
        force_timing: ``"zoh"`` (the logged force is held until the next sample) or
            ``"sampled"`` (an instantaneous sample of a smooth force); module docstring.
        command: commanded position [m] (optional): where the moves start, for the intervals
            (:func:`identification.intervals.move_blocks`); without it, from the velocity.
        drive_cutoff_hz: low-pass cutoff of the ``"smooth"``/``"smooth_play"`` drive [Hz];
            default ``cutoff_hz`` (module docstring: the drive bandwidth).
        memo: a dict the caller keeps across the prepares of one log (the same ``t``, ``position``
            and rate) at several cutoffs: the low-passed position at the first derivative cutoff it
            sees is kept there and read again by a later prepare at that cutoff (the same array: the
            same bits); a log held on disk (identification.store) keeps nothing (memory).
    """
    if force_timing not in FORCE_TIMINGS:
        raise NiasaError(f"force timing must be one of {', '.join(FORCE_TIMINGS)}, got {force_timing!r}")
    t = np.asarray(t, np.float64)
    x = np.asarray(position, np.float64)
    f = np.asarray(force, np.float64)
    n = x.size
    if n < 8:
        raise NiasaError(f"a log needs at least 8 samples to identify from, got {n}")
    fs = float(sample_rate_hz) if sample_rate_hz else 1.0 / float(np.median(np.diff(t)))
    fc = float(cutoff_hz) if cutoff_hz else DEFAULT_CUTOFF_FRACTION * fs
    if not (fc > 0):
        raise NiasaError(f"--cutoff-hz must be > 0, got {cutoff_hz}")
    dc = float(drive_cutoff_hz) if drive_cutoff_hz is not None else fc
    if not (dc > 0):
        raise NiasaError(f"--drive-cutoff-hz must be > 0, got {drive_cutoff_hz}")
    if quantum_m is None:
        quantum_m = encoder_quantum(x)
    edge = int(np.ceil(2.0 * fs / fc)) if edge is None else int(edge)
    segments = tuple(segments) if segments else ((0, n),)
    # the low-passed position itself is kept only where it drives the friction state (memory); a
    # long log's arrays are disk-backed (identification.store) and formed a window at a time
    xs = store.empty(n) if drive in ("smooth", "smooth_play") and dc == fc else None
    v = store.zeros(n)
    a = store.zeros(n)
    w = store.zeros(n)
    z = store.copy(f)
    dt = 1.0 / fs
    for s0, s1 in segments:
        seg = x[s0:s1]
        key = (s0, s1, fs, fc)
        xf = memo.get(key) if memo is not None else None
        if xf is None:
            xf = lowpass(seg, fs, fc, offset=seg[0])  # (read below, never written: a memo may hold it)
            if memo is not None and not store.on_disk(n) and all(k[2:] == (fs, fc) for k in memo):
                memo[key] = xf  # the first derivative cutoff only (the log's own; the probes' are prepared once)
        m = s1 - s0
        fseg = f[s0:s1]
        # a window at a time, in place (no log-length temporaries): the same operations per sample in
        # the same order as (xf[2:] - xf[:-2]) / (2 dt) and (xf[2:] - 2 xf[1:-1] + xf[:-2]) / dt²
        for p, q in store.spans(0, m):
            if xs is not None:
                np.add(xf[p:q], seg[0], out=xs[s0 + p:s0 + q])
            if m < 3:
                continue
            i0, i1 = max(p, 1), min(q, m - 1)  # interior samples of the window
            if i1 > i0:
                vs, as_ = v[s0 + i0:s0 + i1], a[s0 + i0:s0 + i1]
                np.subtract(xf[i0 + 1:i1 + 1], xf[i0 - 1:i1 - 1], out=vs)
                vs /= 2.0 * dt
                np.multiply(xf[i0:i1], 2.0, out=as_)
                np.subtract(xf[i0 + 1:i1 + 1], as_, out=as_)
                as_ += xf[i0 - 1:i1 - 1]
                as_ /= dt * dt
            if force_timing == "zoh":  # u_k held over [t_k, t_k+1): the triangle sees (u_k-1 + u_k)/2
                j0 = max(p, 1)
                if q > j0:
                    zs_ = z[s0 + j0:s0 + q]
                    np.add(fseg[j0:q], fseg[j0 - 1:q - 1], out=zs_)
                    zs_ *= 0.5
            elif i1 > i0:
                z[s0 + i0:s0 + i1] = fseg[i0:i1] + SMOOTH_C * (fseg[i0 + 1:i1 + 1] - 2.0 * fseg[i0:i1] + fseg[i0 - 1:i1 - 1])
        del xf
        lo, hi = s0 + edge, s1 - edge
        for p, q in store.spans(lo, hi):
            w[p:q] = 1.0
    if store.total(w) < 8:
        raise NiasaError(f"the log's contiguous segments are too short for a {fc:g} Hz filter (fewer than 8 usable samples)")
    if drive == "play":
        xd = play_operator(x, play_counts * quantum_m)
    elif drive == "raw":
        xd = store.copy(x)
    elif drive in ("smooth", "smooth_play"):
        xd = xs
        if dc != fc:  # the drive's own bandwidth
            xd = store.empty(n) if len(segments) > 1 else None
            for s0, s1 in segments:
                y = lowpass(x[s0:s1], fs, dc, offset=x[s0])
                for p, q in store.spans(0, y.size):
                    y[p:q] += x[s0]
                if xd is None:  # one segment: the low-passed array is the drive (no second copy)
                    xd = y if (s0, s1) == (0, n) else store.empty(n)
                if xd is not y:
                    for p, q in store.spans(0, y.size):
                        xd[s0 + p:s0 + q] = y[p:q]
                del y
        if drive == "smooth_play":
            xd = play_operator(xd, play_counts * quantum_m)
    else:
        raise NiasaError(f"drive must be 'play', 'raw', 'smooth' or 'smooth_play', got {drive!r}")
    traj = Trajectory(*branches(xd, refine=drive == "smooth"), velocity=v, acceleration=a, force=z, weight=w,
                      smooth_c=np.float64(SMOOTH_C))
    blocks = move_blocks(n, w, command=None if command is None else np.asarray(command, np.float64), velocity=v,
                         sample_rate_hz=fs)
    return Prepared(traj=traj, t=t, position=x, drive=xd, sample_rate_hz=fs, quantum_m=float(quantum_m), cutoff_hz=fc,
                    force_timing=force_timing, raw_force=f, blocks=blocks, drive_mode=drive,
                    drive_cutoff_hz=dc if drive in ("smooth", "smooth_play") else None)


def encoder_quantum(x: np.ndarray) -> float:
    """The encoder resolution [m]: the smallest step between distinct positions (0 if none).  A long
    log's distinct positions are gathered a window at a time (the same set, so the same step)."""
    if not store.on_disk(x.size):
        steps = np.diff(np.unique(x))
    else:
        parts: list[np.ndarray] = []
        held, limit = 0, 4 * store.WINDOW
        for a, b in store.spans(0, x.size):
            parts.append(np.unique(x[a:b]))
            held += parts[-1].size
            if held > limit:  # merged as they come (memory: the distinct values, not the log)
                parts = [np.unique(np.concatenate(parts))]
                held = parts[0].size
                limit = max(limit, 2 * held)
        steps = np.diff(np.unique(np.concatenate(parts)))
    steps = steps[steps > 0]
    return float(steps.min()) if steps.size else 0.0


def branches(drive: np.ndarray, refine: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a drive position [m] into monotone branches: ``(dx, branch, disp, branch_dx)``.

    Branch 0 starts at sample 0 (at ``drive[0]``, force 0); branch j ≥ 1 starts where the sign of
    the non-zero increments changes, at the extreme ``drive[k_j − 1]``.  ``disp[k] = drive[k] −
    start[branch[k]]`` and ``branch_dx[j] = start[j] − start[j − 1]``.  ``branch_dx`` is padded with
    zeros to :func:`branch_bucket` of the log's length (a padding branch has no displacement and no
    sample belongs to it, so every force is unchanged, bit for bit): the branch count depends on the
    data, and a shape that does would compile every jitted program anew for each log of one length.

    ``refine`` (for a smooth drive): the motion reverses between samples, so the sampled extreme
    falls short of the true one, and every hysteresis loop of the model comes out narrower than
    the plant's; the start is put at the vertex of the parabola through the three samples around
    the extreme instead (measured: this removes most of a −0.015 % bias of F_C, with b +0.003 N·s/m,
    on logs whose stage dwells in pre-rolling; ``docs/identification.md``).
    """
    xd = np.asarray(drive, np.float64)
    n = xd.size
    dx = store.empty(n)
    dx[:1] = 0.0
    for a, b in store.spans(1, n):  # np.diff, in place, a window at a time
        np.subtract(xd[a:b], xd[a - 1:b - 1], out=dx[a:b])
    # where the sign of the non-zero increments changes (a block of increments at a time on a long
    # log: the same indices as the sign comparison of all non-zero increments at once)
    bs = reversal_starts(xd)[0]
    ext = store.take(xd, bs - 1)
    if refine and bs.size:
        ok = bs >= 2
        k = np.where(ok, bs, 2)
        y0, y1, y2 = store.take(xd, k - 2), store.take(xd, k - 1), store.take(xd, k)
        curv = y0 - 2.0 * y1 + y2
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(curv != 0, 0.5 * (y0 - y2) / curv, 0.0)  # vertex offset [samples]
        ok &= np.abs(delta) <= 0.5
        ext = np.where(ok, y1 - 0.25 * (y0 - y2) * np.where(ok, delta, 0.0), ext)
    start = np.concatenate([[xd[0]], ext])
    # branch[k] = how many branch starts are at or before k (as searchsorted(bs, arange(n), "right"),
    # without its two int64 arrays of the log's length)
    branch = store.zeros(n, np.int32)
    for a, b in store.spans(0, bs.size):
        branch[bs[a:b]] = 1
    carry = 0
    for a, b in store.spans(0, n):  # np.cumsum in place, a window at a time (integers: the same counts)
        np.cumsum(branch[a:b], out=branch[a:b])
        branch[a:b] += carry
        carry = int(branch[b - 1])
    # displacement relative to the branch start, formed from increments so that absolute positions
    # of ~0.1 m do not cost resolution
    disp = store.empty(n)
    for a, b in store.spans(0, n):  # xd − start[branch], a block at a time (no gathered copy of the log's length)
        np.subtract(xd[a:b], start[branch[a:b]], out=disp[a:b])
    branch_dx = np.zeros(branch_bucket(n, start.size))
    branch_dx[1:start.size] = np.diff(start)
    return dx, branch, disp, branch_dx


def reversal_starts(drive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices where the play-filtered position starts a new branch, and the new direction."""
    drive = np.asarray(drive)
    if drive.size > REVERSAL_BLOCK + 1:  # a long log: the same comparisons a block of increments at a time
        return _reversal_starts_blocked(drive)
    dx = np.diff(drive)
    idx = np.nonzero(dx)[0]
    if idx.size < 2:
        return np.zeros(0, np.int64), np.zeros(0)
    s = np.sign(dx[idx])
    change = np.nonzero(s[1:] != s[:-1])[0] + 1
    return idx[change] + 1, s[change]  # sample index of the first increment of the new branch


#: increments per block of :func:`reversal_starts` on a long log
REVERSAL_BLOCK = 1 << 16


def _reversal_starts_blocked(drive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reversal_starts` a block of increments at a time, the last non-zero increment's
    sign carried across block edges (the same indices and directions)."""
    starts, dirs = [], []
    prev = 0.0  # sign of the last non-zero increment so far (0: none yet)
    for a in range(0, drive.size - 1, REVERSAL_BLOCK):
        dx = np.diff(drive[a:a + REVERSAL_BLOCK + 1])
        idx = np.nonzero(dx)[0]
        if not idx.size:
            continue
        s = np.sign(dx[idx])
        lead = np.concatenate([[prev], s[:-1]])  # each non-zero increment's predecessor's sign
        change = np.nonzero((s != lead) & (lead != 0))[0]
        starts.append(a + idx[change] + 1)
        dirs.append(s[change])
        prev = float(s[-1])
        store.release()
    if not starts:
        return np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(starts).astype(np.int64), np.concatenate(dirs)


def branch_bucket(n: int, n_branches: int) -> int:
    """Length the branch increments of an ``n``-sample log with ``n_branches`` branches are padded
    to: half of :func:`bucket_length` ``(n)`` when they fit in it (a log has about one branch per 5
    samples), else the whole of it (a raw encoder drive that chatters), else ``n_branches``; a
    disk-backed log's (:func:`identification.store.on_disk`) to a multiple of 1/16 of it.  A
    function of the length alone in practice, so that logs of one length share every compiled
    program; the scan over the padding costs little (measured on 1,000,000 samples: padding 196,609
    branches to 1,048,576 adds 10 % to a residual-and-Jacobian pass)."""
    top = bucket_length(max(int(n), 1))
    if store.on_disk(n):  # a long log (disk-backed, identification.store): a multiple of top/16, the
        step = max(top // 16, 1)  # branch arrays are what its fit and checks hold at their length
        return int(-(-max(int(n_branches), 1) // step) * step)
    for size in (top // 2, top):
        if n_branches <= size:
            return int(size)
    return int(n_branches)


def windows(n: int, window: int, weight: np.ndarray):
    """The windows of ``window`` samples of an ``n``-sample log, for passes that hold one at a time:
    per window its first row, the rows of it and one sample either side (clipped at the log's
    ends), its rows (the last window's clipped), their weights (0 beyond the log) and which of
    them are the log's first or last sample."""
    inner_ends = np.zeros(window, bool)
    for a in range(0, n, window):
        store.release()  # a disk-backed log's pages of the window before (identification.store)
        if a >= 1 and a + window + 1 <= n:  # inside the log: slices (views, no gathered copies)
            yield a, slice(a - 1, a + window + 1), slice(a, a + window), weight[a:a + window], inner_ends
            continue
        h = np.clip(np.arange(a - 1, a + window + 1), 0, n - 1)
        rows = np.arange(a, a + window)
        ic = np.minimum(rows, n - 1)
        yield a, h, ic, np.where(rows < n, weight[ic], 0.0), (rows == 0) | (rows == n - 1)
    store.release()


def bucket_length(n: int) -> int:
    """``n`` rounded up to a coarse grid (m·2^e, 8 ≤ m < 16: at most 12.5 % more), so that logs of
    similar lengths share one compiled fit program (the in-process and persistent caches are keyed
    by shape)."""
    if n <= 64:
        return int(n)
    step = 1 << (int(n).bit_length() - 4)
    return int(-(-n // step) * step)


def pad_lengths(trajs: list[Trajectory]) -> tuple[int | None, ...]:
    """The length each field of :class:`Trajectory` is padded to in a batch of ``trajs``: the
    longest, rounded up by :func:`bucket_length` (None for the per-log scalars)."""
    def length(f: str) -> int | None:
        if f == "branch_reset":  # as the branch increments, where any log has resets
            return None if all(tr.branch_reset is None for tr in trajs) else length("branch_dx")
        return None if np.ndim(getattr(trajs[0], f)) == 0 else bucket_length(max(np.shape(getattr(tr, f))[0] for tr in trajs))

    return tuple(length(f) for f in Trajectory._fields)


def pad_one(tr: Trajectory, lengths: tuple[int | None, ...]) -> Trajectory:
    """One trajectory zero-padded to ``lengths`` (:func:`pad_lengths`): weight 0, increments 0,
    padding samples continue the log's last branch without moving, padding branches have no
    displacement, so the fit is unchanged."""
    return Trajectory(*(_pad_field(tr, f, n) for f, n in zip(Trajectory._fields, lengths)))


def device_padded(tr: Trajectory, lengths: tuple[int | None, ...]) -> Trajectory:
    """:func:`pad_one` on the device, a field at a time, none copied on the host where it already has
    its length.  ``jax.device_put``, not ``jnp.asarray``: on the CPU the latter held a second,
    staging copy of a 381 MB array until a later computation (764 MB resident, ``device_put`` 381 MB;
    on 32 MB arrays the two measured alike).  A field padded here is a fresh host array that nothing
    else holds or writes: the device array takes its memory (``may_alias``: no second copy); one
    already of its length (the log's own array) is copied."""
    def put(tr_field: str, n: int | None):
        a = _pad_field(tr, tr_field, n, copy=False)
        if a is None:
            return None
        own = getattr(tr, tr_field)
        fresh = own is None or not np.may_share_memory(a, np.asarray(own))
        return jax.device_put(a, may_alias=True) if fresh else jax.device_put(a)

    return Trajectory(*(put(f, n) for f, n in zip(Trajectory._fields, lengths)))


def _pad_field(tr: Trajectory, field: str, n: int | None, copy: bool = True) -> np.ndarray | None:
    if field == "branch_reset" and (n is None or tr.branch_reset is None):  # no resets: none, or none set
        return None if n is None else np.zeros(n, bool)
    a = np.asarray(getattr(tr, field))
    if n is None or (not copy and a.shape[0] == n):
        return a
    out = np.zeros(n, a.dtype)
    out[:a.shape[0]] = a
    if field == "branch" and a.shape[0]:  # padding samples stay in the log's last branch
        out[a.shape[0]:] = a[-1]
    return out


def pad_stack(trajs: list[Trajectory]) -> Trajectory:
    """Stack trajectories into one batch (leading axis), each field padded by :func:`pad_one` to
    :func:`pad_lengths`."""
    lengths = pad_lengths(trajs)
    padded = [pad_one(tr, lengths) for tr in trajs]
    return Trajectory(*(None if getattr(padded[0], f) is None else np.stack([getattr(tr, f) for tr in padded])
                        for f in Trajectory._fields))


def decimate(prep: Prepared, k: int) -> Prepared:
    """Keep every k-th sample of a prepared log (filtered at the full rate first).  A kept sample is
    usable only if its whole k-window is (no gap or edge inside); the smooth-signal average
    N[F_r] at spacing kT takes c = 1/(12 k²), the same correction in physical time."""
    if k <= 1:
        return prep
    tr = prep.traj
    drive = prep.drive[::k]
    n = (tr.weight.size // k) * k
    wk = tr.weight[:n].reshape(-1, k).min(axis=1) if n else np.zeros(0)
    w = np.zeros(drive.size)
    w[: wk.size] = wk
    traj = Trajectory(*branches(drive, refine=prep.drive_mode == "smooth"), velocity=tr.velocity[::k], acceleration=tr.acceleration[::k],
                      force=tr.force[::k], weight=w, smooth_c=np.float64(tr.smooth_c / k**2))
    return prep._replace(traj=traj, t=prep.t[::k], position=prep.position[::k], drive=drive,
                         sample_rate_hz=prep.sample_rate_hz / k,
                         raw_force=None if prep.raw_force is None else prep.raw_force[::k],
                         blocks=None if prep.blocks is None else prep.blocks[::k])


def concatenate(preps: list[Prepared]) -> Prepared:
    """Several prepared logs as one (for the pooled fit's curvature and checks): the filter edges at
    each junction have zero weight, and each log keeps its own branches, the friction state
    restarting at F = 0 at its first sample (:attr:`Trajectory.branch_reset`), so the residual is
    the stacked residuals of the logs that the pooled fit (``fit.fit_pooled``) minimises."""
    drive = np.concatenate([p.drive for p in preps])
    fields = {f: np.concatenate([getattr(p.traj, f) for p in preps]) for f in ("dx", "disp", "velocity", "acceleration", "force", "weight")}
    used = [int(np.max(p.traj.branch, initial=0)) + 1 for p in preps]  # each log's branches (the rest is padding)
    first = np.cumsum([0] + used[:-1])
    fields["branch"] = np.concatenate([p.traj.branch + np.int32(o) for p, o in zip(preps, first)]).astype(np.int32)
    branch_dx = np.zeros(branch_bucket(drive.size, sum(used)))
    reset = np.zeros(branch_dx.size, bool)
    for p, o, u in zip(preps, first, used):
        branch_dx[o:o + u] = np.asarray(p.traj.branch_dx)[:u]  # [o] = 0: a log's first branch starts where it does
        reset[o] = True
    traj = Trajectory(**fields, branch_dx=branch_dx, smooth_c=np.float64(preps[0].traj.smooth_c), branch_reset=reset)
    raw = [p.raw_force for p in preps]
    blocks, off = [], 0
    for p in preps:  # the logs' moves stay separate blocks
        b = p.blocks if p.blocks is not None else np.zeros(p.position.size, np.int64)
        blocks.append(b + off)
        off += int(b.max(initial=0)) + 1
    return Prepared(traj=traj, t=np.concatenate([p.t for p in preps]), position=np.concatenate([p.position for p in preps]),
                    drive=drive, sample_rate_hz=preps[0].sample_rate_hz, quantum_m=min(p.quantum_m for p in preps),
                    cutoff_hz=preps[0].cutoff_hz, force_timing=preps[0].force_timing,
                    raw_force=None if any(r is None for r in raw) else np.concatenate(raw), blocks=np.concatenate(blocks),
                    drive_mode=preps[0].drive_mode, drive_cutoff_hz=preps[0].drive_cutoff_hz)
