r"""Reference pieces for the servo tests, written from the paper's equations; imports nothing from
``niasa_jax`` (so a shared mistake in the package cannot hide in both sides of a comparison).

* Dahl friction, shape factor i = 1, one monotone increment from force ``F0`` (paper eqs. 20/21):
  $F = sF_C - (sF_C - F_0)\exp(-\sigma|\Delta x|/F_C)$ with $s = \operatorname{sgn}\Delta x$; no
  motion leaves the force unchanged.
* Cycloidal move of distance ``D`` [m] over ``T`` [s] (the README's default profile): position from
  the start $D(\tau - \sin(2\pi\tau)/2\pi)$, acceleration $2\pi D\sin(2\pi\tau)/T^2$,
  $\tau = \operatorname{clip}(t/T, 0, 1)$.  Here in target coordinates (the move ends at 0).
"""

from __future__ import annotations

import math


def dahl_step(force: float, dx: float, sigma: float, f_c: float) -> float:
    """Dahl (i = 1) force [N] after the straight displacement ``dx`` [m] from ``force`` (eqs. 20/21)."""
    if dx == 0.0:
        return force
    s_fc = math.copysign(f_c, dx)
    return s_fc - (s_fc - force) * math.exp(-sigma * abs(dx) / f_c)


def cycloid_target_coords(t: float, distance: float, duration: float) -> tuple[float, float]:
    """Reference position [m] relative to the target and reference acceleration [m/s²] at time ``t``
    of a cycloidal move that starts at −``distance`` at t = 0 and ends at 0 at t = ``duration``."""
    tau = min(max(t / duration, 0.0), 1.0)
    from_start = distance * (tau - math.sin(2 * math.pi * tau) / (2 * math.pi))
    acc = 2 * math.pi * distance / duration**2 * math.sin(2 * math.pi * tau) if t < duration else 0.0
    return -distance + from_start, acc


# ------------------------------------------------------------------------------------------------
# friction laws, one monotone substep at a time (module docstrings of niasa_jax/friction, written
# here from their equations), and a plain PID loop on the stage


class DahlShapeLaw:
    """dF/dx = σ(1 − sF/F_C)^i: with y = 1 − sF/F_C, a = σ|Δx|/F_C, y' = y e^{−a} (i = 1) or
    y'^{1−i} = y^{1−i} + (i − 1)a (y' = 0 once that is ≤ 0)."""

    def __init__(self, sigma, f_c, shape):
        self.sigma, self.f_c, self.i = sigma, f_c, shape

    def init(self, force0):
        self.F = min(max(force0, -self.f_c), self.f_c)
        return self.F

    def step(self, dx, h):
        if dx != 0.0:
            s = math.copysign(1.0, dx)
            y = min(max(1.0 - s * self.F / self.f_c, 0.0), 2.0)
            a = self.sigma * abs(dx) / self.f_c
            if self.i == 1.0:
                y *= math.exp(-a)
            else:
                base = y ** (1.0 - self.i) - (1.0 - self.i) * a
                y = base ** (1.0 / (1.0 - self.i)) if base > 0 else 0.0
            self.F = s * self.f_c * (1.0 - y)
        return self.F


class MaxwellSlipLaw:
    """Elements z_j ← clip(z_j + k_j Δx, ±f_j), F = Σz_j; the initial force F0 shared by the elements
    in proportion to their break forces (every element at the same fraction F0/Σf_j)."""

    def __init__(self, stiffness, break_force):
        self.k, self.f = list(stiffness), list(break_force)

    def init(self, force0):
        frac = min(max(force0 / sum(self.f), -1.0), 1.0)
        self.z = [frac * fj for fj in self.f]
        return sum(self.z)

    def step(self, dx, h):
        self.z = [min(max(zj + kj * dx, -fj), fj) for zj, kj, fj in zip(self.z, self.k, self.f)]
        return sum(self.z)


class LuGreLaw:
    """ż = v − σ0|v|z/g(v), g = F_C + (F_S − F_C)e^{−(v/v_s)²}, F = σ0 z + σ1 ż + σ2 v; over a
    substep v = Δx/h is constant: z' = z_ss + (z − z_ss)e^{−σ0|Δx|/g}, z_ss = sgn(v) g/σ0, and ż is
    the substep mean (z' − z)/h."""

    def __init__(self, sigma0, sigma1, sigma2, f_c, f_s, v_s):
        self.s0, self.s1, self.s2, self.f_c, self.f_s, self.v_s = sigma0, sigma1, sigma2, f_c, f_s, v_s

    def init(self, force0):
        f0 = min(max(force0, -self.f_c), self.f_c)
        self.z, self.F = f0 / self.s0, f0
        return f0

    def step(self, dx, h):
        v = dx / h
        g = self.f_c + (self.f_s - self.f_c) * math.exp(-((v / self.v_s) ** 2))
        z_ss = math.copysign(g / self.s0, dx) if dx != 0.0 else 0.0
        z_new = z_ss + (self.z - z_ss) * math.exp(-self.s0 * abs(dx) / g)
        self.F = self.s0 * z_new + self.s1 * (z_new - self.z) / h + self.s2 * v
        self.z = z_new
        return self.F


class NoFriction:
    def init(self, force0):
        return 0.0

    def step(self, dx, h):
        return 0.0


def pid_loop(law, *, n_steps, mass, viscous, force_limit, kp, ki, kd, distance, duration, servo_period, ff_mass,
             friction0, integral0, substeps=4):
    """One PID move on an ideal encoder in target coordinates (starts at −distance, at rest): per
    servo period the cycloidal reference and its acceleration feedforward, u = k_P e + k_D Δe/T + I
    (I += T k_I e) saturated at ±force_limit and held; the plant m ẍ = u − F_r − b ẋ by velocity
    Verlet with ``substeps`` steps, the friction advanced exactly over each step's displacement, the
    viscous term implicit in the second half-kick.  Returns the sampled positions [m] and forces [N]."""
    m, b, h = mass, viscous, servo_period / substeps
    x, v, F = -distance, 0.0, law.init(friction0)
    integral, prev_e = integral0, 0.0
    xs, us = [], []
    for k in range(n_steps):
        r, a_ref = cycloid_target_coords(k * servo_period, distance, duration)
        e = r - x
        integral += servo_period * ki * e
        u = kp * e + kd * (e - prev_e) / servo_period + integral
        prev_e = e
        u = min(max(u + ff_mass * a_ref, -force_limit), force_limit)
        xs.append(x)
        us.append(u)
        for _ in range(substeps):
            vh = v + 0.5 * h * (u - F - b * v) / m
            xn = x + h * vh
            F = law.step(xn - x, h)
            v = (vh + 0.5 * h * (u - F) / m) / (1 + 0.5 * h * b / m)
            x = xn
    return xs, us
