"""An independent NumPy implementation of the same discretisation, for tests and benchmarks.

Vectorised over trials, a plain Python loop over servo periods; written from the equations in
:mod:`niasa_jax.engine.simulate` (velocity Verlet, exact Dahl update, ZOH force, quantised encoder, PID or
PID + NIASA with the play-operator reversal detection, cycloidal profile, settling metric), sharing
no code with the JAX path.  Supports the Dahl (i = 1) plant, the default study.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _dahl(force: np.ndarray, dx: np.ndarray, sigma: np.ndarray, f_c: np.ndarray) -> np.ndarray:
    s = np.sign(dx)
    return force + (s * f_c - force) * (1.0 - np.exp(-(sigma / f_c) * np.abs(dx)))


def _cycloid_remaining(u: np.ndarray) -> np.ndarray:
    """p(u) = (θ − sin θ)/2π at θ = 2πu, series below θ = 0.5 as in the JAX path."""
    th = 2 * np.pi * u
    t2 = th * th
    series = th * t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0))))
    return np.where(th < 0.5, series, th - np.sin(th)) / (2 * np.pi)


def simulate_numpy(p: Any, tolerances: np.ndarray, n_steps: int, substeps: int, controller: str,
                   trace: bool = False) -> dict[str, np.ndarray]:
    """Simulate a batch of trials; ``p`` is a batched :class:`TrialParams` of NumPy arrays.

    Returns ``settle_index`` [B, K] (first sample inside the band for good, ``n_steps`` if never),
    ``final_position`` [B] and, with ``trace``, ``measurement`` [n_steps, B].
    """
    st, fr, cp = p.stage, p.friction, p.controller
    B = np.shape(p.distance)[0]
    dt = p.servo_period
    h = dt / substeps
    m, b = st.mass, st.viscous
    D, T = p.distance, p.duration
    q, phase = st.encoder_resolution, st.encoder_phase
    k_end = np.ceil(T / dt - 1e-9).astype(np.int64)
    tol = np.asarray(tolerances)[None, :]

    x = -D.copy()
    v = np.zeros(B)
    F = np.clip(p.friction0, -fr.f_c, fr.f_c)

    def meas_of(x):
        return np.where(q > 0, q * (np.round(x / np.where(q > 0, q, 1.0) + phase) - phase), x)

    y = meas_of(x)
    integral = p.integral0.copy()
    prev_e = -D - y
    xf = y.copy()
    s_dir = p.direction0.astype(float).copy()
    F_hat = np.clip(p.model_force0, -cp.f_c_hat, cp.f_c_hat) if controller == "niasa" else None
    last_out = np.full((B, tol.shape[1]), -1, dtype=np.int64)
    meas_trace = np.empty((n_steps, B)) if trace else None

    for k in range(n_steps):
        t = k * dt
        tau = np.clip(t / T, 0.0, 1.0)
        moving = t < T
        r = -D * _cycloid_remaining(1.0 - tau)
        a_ref = np.where(moving, 2 * np.pi * D / T**2 * np.sin(2 * np.pi * tau), 0.0)
        y = meas_of(x)
        e = r - y
        if controller == "niasa":
            xf_new = np.clip(xf, y - cp.play_half_width, y + cp.play_half_width)
            dxf = xf_new - xf
            moved = np.abs(dxf) > cp.play_min_step  # rounding-noise steps are dropped (control/play.py)
            dxf = np.where(moved, dxf, 0.0)
            xf_new = np.where(moved, xf_new, xf)
            s_dir = np.where(dxf > 0, 1.0, np.where(dxf < 0, -1.0, s_dir))
            F_hat = _dahl(F_hat, dxf, cp.sigma_hat, cp.f_c_hat)  # type: ignore[arg-type]  # set for niasa
            xf = xf_new
            k_hat = cp.sigma_hat * np.maximum(1.0 - s_dir * F_hat / cp.f_c_hat, 0.0)
            ki = (k_hat + cp.kp) / cp.tau_d
        else:
            ki = cp.ki
        integral = integral + dt * ki * e
        u = cp.kp * e + cp.kd * (e - prev_e) / dt + integral
        prev_e = e
        u = np.clip(u + p.ff_mass * a_ref, -st.force_limit, st.force_limit)
        after = k >= k_end
        outside = after[:, None] & (np.abs(e)[:, None] > tol)
        last_out = np.where(outside, k, last_out)
        if trace:
            meas_trace[k] = y  # type: ignore[index]  # allocated when trace
        for _ in range(substeps):
            vh = v + 0.5 * h * (u - F - b * v) / m
            x_new = x + h * vh
            F = _dahl(F, x_new - x, fr.sigma, fr.f_c)
            x = x_new
            v = (vh + 0.5 * h * (u - F) / m) / (1.0 + 0.5 * h * b / m)
    settled = (last_out < n_steps - 1) & (k_end < n_steps)[:, None]
    first_inside = np.maximum(last_out + 1, k_end[:, None])
    out = {"settle_index": np.where(settled, first_inside, n_steps), "final_position": x}
    if trace:
        out["measurement"] = meas_trace
    return out
