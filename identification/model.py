r"""Differentiable prediction of the logged motor force from the logged trajectory.

The stage obeys $m\ddot x = u - F_r - b\dot x$ (the plant of ``niasa_jax.simulate``), so the
logged force is predicted by the inverse dynamic model

$$\hat u_k = m\,\ddot x_k + b\,\dot x_k + F_r(x_{0..k};\,\sigma, F_C) + u_0,$$

with $F_r$ the Dahl friction force (eq. 2 of the paper, shape factor $i = 1$) driven by the measured
position, updated exactly along each increment with :func:`niasa_jax.friction.dahl.dahl_step` in
one :func:`jax.lax.scan` (eqs. 20–23: a new branch starts at every reversal of the data).

Two host-side choices (measured in ``docs/identification.md``):

* **Dahl drive.**  The quantised encoder chatters by a count back and forth while the stage dwells;
  every flip is a reversal of the Dahl model, and a train of them relaxes the model force towards
  zero ($F \to F e^{-2a}$ per flip pair, $a = \sigma q/F_C$) although the contact does not move.
  Three remedies were measured on simulated logs (``docs/identification.md``): the raw encoder
  (``drive="raw"``: σ, F_C errors up to 2.4 %, 2.6 %), a play operator of one count on it
  (``"play"``: up to 1.2 %, 1.4 %; wider play biases F_C further down) and the zero-phase low-passed
  position used for the derivatives (``"smooth"``, the default: up to 0.75 %, 0.25 %).  The low-pass
  removes the one-count flips (they are at the top of the spectrum) and, unlike the play operator,
  does not delay the drive; a play operator can still be put on top (``"smooth_play"``).
* **Velocity and acceleration.** Zero-phase Butterworth low-pass (4th order, ``filtfilt``, default
  cutoff 0.1 × sample rate: 800 Hz at 8 kHz, 100 Hz at 1 kHz like the EMPS reference
  identification) of the position within each contiguous segment, then central differences.  The
  first and last ``edge`` samples of a segment (filter transients) get zero weight, so nothing is
  differenced across a gap.

Units: σ [N/m], F_C [N], m [kg], b [N·s/m], offset $u_0$ [N], x [m], t [s].  The jitted core
(:func:`predict_force`, :func:`residuals`, :func:`loss`) is written for one log; batches of logs are
padded to a common length (weight 0, increment 0) and vmapped by :mod:`identification.fit`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.errors import NiasaError
from niasa_jax.friction.dahl import dahl_step

Array = jax.Array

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
    """

    dx: Array  # increments of the play-filtered position [m], dx[0] = 0
    branch: Array  # int, index of the monotone branch each sample belongs to, shape (n,)
    disp: Array  # displacement from the start of the sample's branch [m], shape (n,)
    branch_dx: Array  # displacement from one branch start to the next [m], shape (B,), [0] = 0
    velocity: Array  # filtered velocity ẋ [m/s]
    acceleration: Array  # filtered acceleration ẍ [m/s²]
    force: Array  # logged motor force [N]
    weight: Array  # residual weight, 0 or 1 [-]


class Prepared(NamedTuple):
    """Host-side view of a prepared log (NumPy), with the signals the report needs."""

    traj: Trajectory  # NumPy arrays of the fields of :class:`Trajectory`
    t: np.ndarray  # sample times [s]
    position: np.ndarray  # encoder position [m]
    drive: np.ndarray  # play-filtered position driving the Dahl model [m]
    sample_rate_hz: float
    quantum_m: float  # encoder resolution used for the play operator [m]
    cutoff_hz: float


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


def dahl_force_branches(branch_dx: Array, branch: Array, disp: Array, sigma: Array, f_c: Array,
                        force0: Array | float = 0.0) -> Array:
    """The same forces as :func:`dahl_force`, computed branch by branch (eqs. 20–23).

    Within a monotone branch the Dahl force is closed-form in the displacement from the branch
    start, $F = sF_C - (sF_C - F_b)e^{-\\sigma|x - x_b|/F_C}$ = ``dahl_step(F_b, x - x_b)``, and
    each branch starts with the previous branch's force at the reversal.  So one ``lax.scan``
    over the B branches gives the start forces $F_b$, and every sample follows elementwise.  On the
    CPU this is ~20× faster than the per-sample scan (a 1,000,000-sample log has a few thousand
    branches), and equal to it to rounding (tested).
    """

    def body(f, d):
        f_next = dahl_step(f, d, sigma, f_c)
        return f_next, f_next

    f0 = jnp.asarray(force0, dtype=jnp.result_type(disp, sigma))
    _, starts = jax.lax.scan(body, f0, branch_dx)  # force at the start of each branch
    return dahl_step(starts[branch], disp, sigma, f_c)


def predict_force(params: ModelParams, traj: Trajectory) -> Array:
    """Predicted motor force $m\\ddot x + b\\dot x + F_r + u_0$ [N], shape (n,)."""
    fr = dahl_force_branches(traj.branch_dx, traj.branch, traj.disp, params.sigma, params.f_c)
    return params.mass * traj.acceleration + params.viscous * traj.velocity + fr + params.offset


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
        return x.copy()
    # work relative to the first sample: absolute positions of 0.1 m keep only ~1e-17 m resolution
    return x[0] + np.asarray(_play(jax.numpy.asarray(x - x[0]), jax.numpy.asarray(float(half_width))))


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


def _lowpass(x: np.ndarray, fs: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase 4th-order Butterworth low-pass, done in the frequency domain with NumPy.

    Same gain as ``scipy.signal.filtfilt(*butter(4, fc))`` (tested against it: interior samples
    agree to ~1e-9 of the signal's range); the ends are handled by odd (point-symmetric) extension
    over a few filter time constants, like filtfilt's padding.  No scipy at run time.
    """
    x = np.asarray(x, np.float64)
    if cutoff_hz >= 0.5 * fs or x.size < 16:
        return x.copy()
    pad = int(min(x.size - 1, max(15, 8 * fs / cutoff_hz)))
    left = 2.0 * x[0] - x[pad:0:-1]
    right = 2.0 * x[-1] - x[-2:-pad - 2:-1]
    ext = np.concatenate([left, x, right])
    n = ext.size
    nfft = 1 << int(np.ceil(np.log2(n)))  # fast sizes; the tail of zeros is beyond the padding
    # remove the linear trend across the extension so the circular wrap adds no step
    ramp = ext[0] + (ext[-1] - ext[0]) * np.arange(n) / (n - 1)
    spec = np.fft.rfft(ext - ramp, nfft)
    y = np.fft.irfft(spec * zero_phase_butterworth_gain(nfft, fs, cutoff_hz), nfft)[:n] + ramp
    return y[pad:pad + x.size]


def prepare(t: np.ndarray, position: np.ndarray, force: np.ndarray, *, segments=None, sample_rate_hz: float | None = None,
            cutoff_hz: float | None = None, quantum_m: float | None = None, play_counts: float = 1.0,
            edge: int | None = None, drive: str = "smooth") -> Prepared:
    """Turn a log's arrays into a :class:`Trajectory` (host side, NumPy/SciPy).

    Args:
        t, position, force: sample times [s], encoder position [m], motor force [N].
        segments: contiguous ``(start, stop)`` ranges (a gap splits the log); default one segment.
        sample_rate_hz: nominal rate [Hz]; default 1 / median step.
        cutoff_hz: low-pass cutoff for ẋ, ẍ [Hz]; default 0.1 × rate.
        quantum_m: encoder resolution [m]; default the smallest step between distinct positions.
        play_counts: play half-width in encoder counts (``drive="play"`` or ``"smooth_play"``).
        edge: samples at each segment end with zero weight; default 2 × rate / cutoff.
        drive: what drives the Dahl state: ``"smooth"`` (default: the low-passed position),
            ``"play"`` (play operator on the encoder), ``"smooth_play"`` (play on the low-passed
            position) or ``"raw"`` (the encoder itself); see ``docs/identification.md``.
    """
    t = np.asarray(t, np.float64)
    x = np.asarray(position, np.float64)
    f = np.asarray(force, np.float64)
    n = x.size
    if n < 8:
        raise NiasaError(f"a log needs at least 8 samples to identify from, got {n}")
    fs = float(sample_rate_hz) if sample_rate_hz else 1.0 / float(np.median(np.diff(t)))
    fc = float(cutoff_hz) if cutoff_hz else 0.1 * fs
    if not (fc > 0):
        raise NiasaError(f"--cutoff-hz must be > 0, got {cutoff_hz}")
    if quantum_m is None:
        steps = np.diff(np.unique(x))
        steps = steps[steps > 0]
        quantum_m = float(steps.min()) if steps.size else 0.0
    edge = int(np.ceil(2.0 * fs / fc)) if edge is None else int(edge)
    segments = tuple(segments) if segments else ((0, n),)
    xs = np.empty(n)
    v = np.zeros(n)
    a = np.zeros(n)
    w = np.zeros(n)
    dt = 1.0 / fs
    for s0, s1 in segments:
        seg = x[s0:s1]
        xf = _lowpass(seg - seg[0], fs, fc) + seg[0]
        xs[s0:s1] = xf
        if s1 - s0 >= 3:
            v[s0:s1] = np.gradient(xf, dt)
            a[s0:s1] = np.gradient(v[s0:s1], dt)
        lo, hi = s0 + edge, s1 - edge
        if hi > lo:
            w[lo:hi] = 1.0
    if w.sum() < 8:
        raise NiasaError(f"the log's contiguous segments are too short for a {fc:g} Hz filter (fewer than 8 usable samples)")
    if drive == "play":
        xd = play_operator(x, play_counts * quantum_m)
    elif drive == "raw":
        xd = x.copy()
    elif drive == "smooth":
        xd = xs
    elif drive == "smooth_play":
        xd = play_operator(xs, play_counts * quantum_m)
    else:
        raise NiasaError(f"drive must be 'play', 'raw', 'smooth' or 'smooth_play', got {drive!r}")
    traj = Trajectory(*branches(xd), velocity=v, acceleration=a, force=f.copy(), weight=w)
    return Prepared(traj=traj, t=t, position=x, drive=xd, sample_rate_hz=fs, quantum_m=float(quantum_m), cutoff_hz=fc)


def branches(drive: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a drive position [m] into monotone branches: ``(dx, branch, disp, branch_dx)``.

    Branch 0 starts at sample 0 (at ``drive[0]``, force 0); branch j ≥ 1 starts where the sign of
    the non-zero increments changes, at the extreme ``drive[k_j − 1]``.  ``disp[k] = drive[k] −
    start[branch[k]]`` and ``branch_dx[j] = start[j] − start[j − 1]``.
    """
    xd = np.asarray(drive, np.float64)
    dx = np.concatenate([[0.0], np.diff(xd)])
    nz = np.nonzero(dx)[0]
    s = np.sign(dx[nz])
    bs = nz[1:][s[1:] != s[:-1]] if nz.size > 1 else np.zeros(0, np.int64)
    start = np.concatenate([[xd[0]], xd[bs - 1]])
    branch = np.searchsorted(bs, np.arange(xd.size), side="right").astype(np.int32)
    # displacement relative to the branch start, formed from increments so that absolute positions
    # of ~0.1 m do not cost resolution
    disp = xd - start[branch]
    branch_dx = np.concatenate([[0.0], np.diff(start)])
    return dx, branch, disp, branch_dx


def pad_stack(trajs: list[Trajectory]) -> Trajectory:
    """Stack trajectories into one batch (leading axis), each field zero-padded to the longest
    (weight 0, increments 0: padding samples continue the last branch without moving)."""

    def stack(field):
        arrs = [np.asarray(getattr(tr, field)) for tr in trajs]
        n = max(a.shape[0] for a in arrs)
        if field == "branch":  # padding samples stay in the log's last branch
            return np.stack([np.pad(a, (0, n - a.shape[0]), mode="edge") for a in arrs])
        return np.stack([np.pad(a, (0, n - a.shape[0])) for a in arrs])

    return Trajectory(*(stack(f) for f in Trajectory._fields))
