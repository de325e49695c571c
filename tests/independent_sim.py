r"""An independent closed-loop stage-log simulator, plain NumPy, written from the equations.

It imports nothing from ``niasa_jax`` or ``identification``: its friction laws, plant integrator,
PID, zero-order hold, actuator and encoder are its own, so that the identifier is validated on
logs its own code did not write (issue 10).  Logs are returned as NumPy arrays; callers write them
as MCAP with ``identification.write_log`` (see :func:`write_mcap` in the callers).

Plant, between servo samples (``substeps`` ≥ 32 classic Runge–Kutta steps per servo period):

$$m\ddot x = f(t) + d(t) - F_r - b\dot x,$$

with $f$ the motor force, $d$ an unlogged disturbance and $F_r$ the friction force.  The friction
state is advanced *along the displacement* of each RK stage from the substep start with the law's
exact solution for a monotone displacement (Dahl, Maxwell-slip) or for a constant velocity
(LuGre), never by an explicit step of the stiff friction ODE:

* **Dahl** (shape $i$): $dF/dx = \sigma\,(1 - s F/F_C)^i$, $s = \operatorname{sgn}\dot x$.  With
  $y = 1 - sF/F_C$ and $a = \sigma|\Delta x|/F_C$: $y' = y e^{-a}$ for $i = 1$, and for $i \ne 1$
  the separable $dy/da = -y^i$ gives $y'^{1-i} = y^{1-i} + (i-1)a$ ($y' = 0$ once that is ≤ 0).
* **Maxwell-slip**: elements $z_j \leftarrow \operatorname{clip}(z_j + k_j\Delta x, -f_j, f_j)$,
  $F = \sum_j z_j$; :func:`maxwell_elements` picks geometric break displacements and
  stiffnesses from the drop of a Dahl curve's tangent, so that $\sum k_j = \sigma$, $\sum f_j = F_C$.
* **LuGre**: $\dot z = v - \sigma_0|v| z/g(v)$, $g = F_C + (F_S - F_C)e^{-(v/v_s)^2}$,
  $F = \sigma_0 z + \sigma_1\dot z + \sigma_2 v$; over a stage $z$ follows the exact exponential for the
  stage's mean velocity $\Delta x/\tau$.

Servo loop at sample $k$ ($t_k = kT$): encoder $x_{m} = q\,\mathrm{round}(x/q)$ of the absolute
position; $e_k = r_k - x_m$; PID $u_k = k_P e_k + k_D(e_k - e_{k-1})/T + I_k$,
$I_k = I_{k-1} + T k_I e_k$; plus acceleration feedforward $\hat m\,\ddot r_k$.  Force timing:

* ``"zoh"``: the plant receives $u_k$ from $t_k$ to $t_{k+1}$ (a digital drive); the log holds
  $u_k$ stamped $t_k$.
* ``"sampled"``: a current loop makes the motor force a first-order lag of the command,
  $\dot f = (u_k - f)/\tau_a$ (exact exponential within the period), and the log holds the
  instantaneous force $f(t_k)$ (a force sensor).

The logged force is $u_k + u_0 + n_k$ (offset $u_0$, Gaussian noise $n_k$); the plant never sees
$u_0$ or $n_k$.  The disturbance $d$ is a constant plus an optional random force held per servo
period (AR(1) with correlation time ``disturbance_tau_s``), never logged.

Effects of real machines (issue 21), each off by default:

* **Asymmetric and velocity-dependent Coulomb level** (Dahl, $i = 1$): the level is
  $F_{C,s}\,g(v)$ with $F_{C,+}$ = ``f_c``, $F_{C,-}$ = ``f_c_negative`` and the Stribeck factor
  $g(v) = 1 + (F_S/F_C - 1)e^{-(v/v_s)^2}$; along a stage $F' = sL - (sL - F)e^{-\sigma|\Delta x|/L}$
  with $L = F_{C,s}\,g(v)$ at the stage's velocity (the exact solution for a constant level).
* **Compliant transmission with lost motion**: a motor mass $m_m$ (``motor_mass``, the actuator
  and the disturbance act on it) and the load $m$ (``mass``, friction and $b$ act on it), joined by
  $F_t = k\,\mathrm{dz}(x_m - x) + c\,(\dot x_m - \dot x)[\,|x_m - x| > \beta\,]$,
  $\mathrm{dz}(\delta) = \operatorname{sgn}\delta\,\max(|\delta| - \beta, 0)$, $\beta$ = ``backlash``/2:
  $m_m\ddot x_m = f + d - F_t$, $m\ddot x = F_t - F_r - b\dot x$; the encoder reads $x$ or $x_m$
  (``encoder_side``).
* **Load cell** (``load_cell``): the logged force is $F_t(t_k)$ (an instantaneous sample, so the
  stage metadata says ``force_timing: sampled``) plus the offset, ``force_noise_std`` and the
  cell's own noise ``load_cell_noise_std``.

Move schedules: :func:`settle_and_dwell` (cycloidal 1–5 mm moves, alternating, 0.25 s dwell, no
feedforward: issue 10's logs) and :func:`micro_moves` (log-uniform 1 µm … 5 mm with a 10 %-off
feedforward mass, like ``niasa log`` makes).  Everything is vectorised over a batch of trials
(NumPy arrays of shape (B,)); a single trial runs on Python floats, which is ~15× faster than
NumPy on one-element arrays.  Units: SI throughout.
"""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Any

import numpy as np

# ------------------------------------------------------------------------------------------------
# truth and schedule


@dataclasses.dataclass(frozen=True)
class Truth:
    """One simulated stage: friction law and its numbers, plant, controller, sensors (SI units)."""

    friction: str = "dahl"  # "dahl", "maxwell_slip" or "lugre"
    sigma: float = 8e6  # initial stiffness σ (Dahl, Σk of Maxwell-slip, LuGre σ0) [N/m]
    f_c: float = 0.62  # Coulomb level F_C (Dahl, Σf of Maxwell-slip, LuGre) [N]
    shape: float = 1.0  # Dahl shape factor i [-]
    n_elements: int = 8  # Maxwell-slip elements
    lugre_sigma1: float = 300.0  # LuGre bristle damping σ1 [N s/m]
    lugre_sigma2: float = 0.0  # LuGre viscous σ2 [N s/m] (the stage's b is separate)
    lugre_stribeck_ratio: float = 1.2  # F_S / F_C [-]
    lugre_v_s: float = 1e-3  # Stribeck velocity [m/s]
    mass: float = 1.8  # [kg]
    viscous: float = 0.0  # b [N s/m]
    kp: float = 0.8e6  # [N/m]
    kd: float = 850.0  # [N s/m]
    ki: float = 0.8e6 / 0.05  # [N/(m s)]
    ff_mass: float = 0.0  # acceleration feedforward mass [kg] (0: none)
    servo_rate: float = 8000.0  # [Hz]
    substeps: int = 64  # RK4 steps per servo period (>= 32)
    encoder: float = 61e-12  # encoder resolution q [m] (0: no quantisation)
    force_timing: str = "zoh"  # "zoh" or "sampled" (see module docstring)
    actuator_tau_s: float = 50e-6  # current-loop lag for "sampled" [s]
    force_offset: float = 0.0  # u_0, added to the logged force only [N]
    force_noise_std: float = 0.0  # logged-force noise [N]
    disturbance: float = 0.0  # constant unlogged force on the plant [N]
    disturbance_std: float = 0.0  # random unlogged force, std [N]
    disturbance_tau_s: float = 0.0  # its correlation time [s] (0: white per servo period)
    x0: float = 0.05  # absolute start position [m]
    # effects of real machines (issue 21); the defaults leave the plant above unchanged
    f_c_negative: float = 0.0  # Dahl: Coulomb level for negative velocity [N] (0: = f_c, symmetric)
    stribeck_ratio: float = 1.0  # Dahl: F_S / F_C of the velocity-dependent level g(v) [-] (1: none)
    stribeck_v_s: float = 1e-3  # its Stribeck velocity [m/s]
    transmission_stiffness: float = 0.0  # k of a spring between motor and load [N/m] (0: rigid, one mass)
    transmission_damping: float = 0.0  # c in parallel with it, acting only in contact [N s/m]
    motor_mass: float = 0.0  # the motor side of a compliant drive [kg] (``mass`` is then the load)
    backlash: float = 0.0  # lost motion: the total gap of the transmission [m] (needs a stiffness)
    encoder_side: str = "load"  # compliant drive: the encoder reads the "load" or the "motor"
    load_cell: bool = False  # log the transmission force at t_k (a load cell) instead of the motor force
    load_cell_noise_std: float = 0.0  # the load cell's own noise [N]

    def as_metadata(self) -> dict[str, str]:
        return {k: str(v) for k, v in dataclasses.asdict(self).items()}


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Moves: start times [s], start positions relative to x0 [m], signed distances [m], durations [s]."""

    t_start: np.ndarray
    x_start: np.ndarray
    distance: np.ndarray
    duration: np.ndarray
    t_end: float  # end of the record [s]


def _duration(d: float) -> float:
    # keep the peak acceleration of the paper's 5 mm / 154 ms cycloidal move
    return 0.154 * math.sqrt(abs(d) / 5e-3)


def settle_and_dwell(rng: np.random.Generator, n_moves: int = 24, dmin: float = 1e-3, dmax: float = 5e-3,
                     dwell_s: float = 0.25, min_duration_s: float = 5e-3) -> Schedule:
    """Cycloidal moves of uniform random length in [dmin, dmax], alternating direction, each
    followed by a dwell (issue 10's settle-and-dwell logs)."""
    t, x, rows = dwell_s, 0.0, []
    for j in range(n_moves):
        d = float(rng.uniform(dmin, dmax)) * (1.0 if j % 2 == 0 else -1.0)
        T = max(_duration(d), min_duration_s)
        rows.append((t, x, d, T))
        t += T + dwell_s
        x += d
    return _schedule(rows, t)


def micro_moves(rng: np.random.Generator, n_moves: int = 20, dmin: float = 1e-6, dmax: float = 5e-3,
                dwell_s: float = 0.2, servo_rate: float = 8000.0, travel: float = 0.1) -> Schedule:
    """Log-uniform distances in [dmin, dmax]; the direction flips after a move with probability 0.7
    and whenever the travel would be left (the kind of moves ``niasa log`` makes)."""
    t, x, s, rows = dwell_s, 0.0, 1.0, []
    for _ in range(n_moves):
        d = math.exp(rng.uniform(math.log(dmin), math.log(dmax)))
        if abs(x + s * d) > 0.5 * travel:
            s = -s
        T = max(_duration(d), 4.0 / servo_rate)
        rows.append((t, x, s * d, T))
        t += T + dwell_s
        x += s * d
        if rng.uniform() < 0.7:
            s = -s
    return _schedule(rows, t)


def _schedule(rows, t_end) -> Schedule:
    a = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return Schedule(a[:, 0], a[:, 1], a[:, 2], a[:, 3], float(t_end))


def reference(sched: Schedule, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cycloidal reference relative to x0 and its acceleration at times ``t``:
    $r = x_s + D(\\tau - \\sin 2\\pi\\tau / 2\\pi)$, $\\ddot r = 2\\pi D \\sin(2\\pi\\tau)/T^2$."""
    j = np.searchsorted(sched.t_start, t, side="right") - 1
    jj = np.maximum(j, 0)
    tau = np.clip((t - sched.t_start[jj]) / sched.duration[jj], 0.0, 1.0)
    D, T = sched.distance[jj], sched.duration[jj]
    r = sched.x_start[jj] + D * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi))
    a = np.where(tau < 1.0, 2 * np.pi * D * np.sin(2 * np.pi * tau) / T**2, 0.0)
    return np.where(j >= 0, r, 0.0), np.where(j >= 0, a, 0.0)


# ------------------------------------------------------------------------------------------------
# arithmetic on Python floats (one trial) or NumPy arrays (a batch)

SCALAR = types.SimpleNamespace(exp=math.exp, copysign=math.copysign, maximum=max, abs=abs)
ARRAY = types.SimpleNamespace(exp=np.exp, copysign=np.copysign, maximum=np.maximum, abs=np.abs)


# ------------------------------------------------------------------------------------------------
# friction laws: force after a displacement d [m] from the substep-start state, in time tau [s],
# at velocity v [m/s]; and the state after the whole substep


class DahlLaw:
    def __init__(self, sigma, f_c, shape, xp, f_c_negative=0.0, stribeck_ratio=1.0, stribeck_v_s=1e-3):
        self.r, self.f_c, self.shape, self.xp = sigma / f_c, f_c, shape, xp
        self.unit = bool(np.all(np.asarray(shape) == 1.0))
        fcn = np.where(np.asarray(f_c_negative) > 0, f_c_negative, f_c)
        self.levels = bool(np.any(fcn != np.asarray(f_c)) or np.any(np.asarray(stribeck_ratio) != 1.0))
        if self.levels:  # asymmetric and/or velocity-dependent level: the general exponential (i = 1 only)
            if not self.unit:
                raise ValueError("an asymmetric or Stribeck Dahl level needs shape 1")
            if xp is SCALAR:
                fcn = float(fcn)
            mid, half = 0.5 * (f_c + fcn), 0.5 * (f_c - fcn)
            sig, ratio, vs, exp, copysign, fabs = sigma, stribeck_ratio, stribeck_v_s, xp.exp, xp.copysign, xp.abs

            def force(F, d, v=0.0, tau=None):
                # the level at the stage's mean velocity d/τ (a midpoint rule along the stage: second
                # order, where the end velocity would be first order); d = τ = 0: at v
                if tau is not None and not (isinstance(tau, float) and tau == 0.0):
                    v = d / xp.maximum(tau, 1e-300)
                s = copysign(1.0, d)
                level = (mid + half * s) * (1.0 + (ratio - 1.0) * exp(-(v / vs) ** 2))
                return s * level - (s * level - F) * exp(-sig * fabs(d) / level)

            self.force = force
        elif self.unit:  # the common case as a closure over locals: the time loop's hot spot
            r, exp, copysign, fabs = self.r, xp.exp, xp.copysign, xp.abs

            def force(F, d, v=None, tau=None):
                sfc = copysign(f_c, d)
                return sfc - (sfc - F) * exp(-r * fabs(d))

            self.force = force

    def init(self, batch):
        return 0.0 if batch is None else np.zeros(batch)

    def force(self, F, d, v=None, tau=None):
        xp = self.xp
        sfc = xp.copysign(self.f_c, d)  # s F_C; d = 0 returns F exactly (e^0 = 1)
        if self.unit:
            return sfc - (sfc - F) * xp.exp(-self.r * xp.abs(d))
        # a batch may mix i = 1 (the exponential) with i != 1 (the power law); 1 - i = 0 never divides
        one_m_i = 1.0 - np.asarray(self.shape, dtype=float)
        unit = one_m_i == 0.0
        safe = np.where(unit, 1.0, one_m_i)
        y = xp.maximum(1.0 - F / sfc, 1e-300)
        base = xp.maximum(y**safe - safe * self.r * xp.abs(d), 0.0)
        y_new = np.where(unit, y * xp.exp(-self.r * xp.abs(d)), base ** (1.0 / safe))
        return sfc * (1.0 - y_new)

    def advance(self, F, d, v, h):
        return self.force(F, d, v, h) if self.levels else self.force(F, d)

    def value(self, F):
        return F


def dahl_branch_forces(x: np.ndarray, sigma: float, f_c: float) -> np.ndarray:
    """Dahl i = 1 friction force at each sample of the position record ``x`` [m], sample by sample
    by the paper's branch formula (eq. 20), from zero force; σ [N/m], F_C [N]."""
    f, out = 0.0, []
    for d in np.diff(x, prepend=x[0]):
        if d != 0:
            s = math.copysign(1.0, d)
            f = s * f_c - (s * f_c - f) * math.exp(-sigma * abs(d) / f_c)
        out.append(f)
    return np.array(out)


def maxwell_elements(sigma: float, f_c: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Stiffnesses k_j [N/m] and break forces f_j [N] of n elements, Σk = σ, Σf = F_C: break
    displacements geometric from 0.1 to 5 F_C/σ, k_j the drop of σe^{−σx/F_C} between midpoints."""
    c = 0.1 * 50.0 ** (np.arange(n) / max(n - 1, 1))  # break displacement in units of F_C/σ
    edges = np.concatenate([[0.0], np.sqrt(c[:-1] * c[1:]), [np.inf]])
    w = np.exp(-edges[:-1]) - np.exp(-edges[1:])
    k = sigma * w / w.sum()
    f = k * c * (f_c / sigma)
    return k, f * (f_c / f.sum())


class MaxwellLaw:
    def __init__(self, sigma, f_c, n, batch):
        ks, fs = zip(*(maxwell_elements(s, f, n) for s, f in np.broadcast(np.atleast_1d(sigma), np.atleast_1d(f_c))))
        self.k, self.f = np.array(ks), np.array(fs)  # (B, n)
        self.scalar = batch is None
        if self.scalar:  # one trial: Python lists, ~5x faster than NumPy on 8 elements
            self.k, self.f = self.k[0].tolist(), self.f[0].tolist()

    def init(self, batch):
        return [0.0] * len(self.k) if self.scalar else np.zeros_like(self.k)

    def _z(self, z, d):
        if self.scalar:
            return [min(max(zj + kj * d, -fj), fj) for zj, kj, fj in zip(z, self.k, self.f)]
        return np.clip(z + self.k * np.asarray(d)[..., None], -self.f, self.f)

    def force(self, z, d, v=None, tau=None):
        return sum(self._z(z, d)) if self.scalar else self._z(z, d).sum(axis=-1)

    def advance(self, z, d, v, h):
        return self._z(z, d)

    def value(self, z):
        return sum(z) if self.scalar else z.sum(axis=-1)


class LuGreLaw:
    def __init__(self, t: Truth | Any, xp):
        self.s0, self.s1, self.s2, self.fc = t["sigma"], t["lugre_sigma1"], t["lugre_sigma2"], t["f_c"]
        self.fs, self.vs, self.xp = t["f_c"] * t["lugre_stribeck_ratio"], t["lugre_v_s"], xp

    def init(self, batch):
        return (0.0, 0.0) if batch is None else (np.zeros(batch), np.zeros(batch))

    def _g(self, v):
        return self.fc + (self.fs - self.fc) * self.xp.exp(-(v / self.vs) ** 2)

    def _z(self, z, d, tau):
        if isinstance(tau, float) and tau == 0.0:
            return z
        xp = self.xp
        g = self._g(d / xp.maximum(tau, 1e-300))
        zss = xp.copysign(1.0, d) * g / self.s0
        return zss + (z - zss) * xp.exp(-self.s0 * xp.abs(d) / g)

    def force(self, state, d, v, tau):
        z = self._z(state[0], d, tau)
        zdot = v - self.s0 * self.xp.abs(v) * z / self._g(v)
        return self.s0 * z + self.s1 * zdot + self.s2 * v

    def advance(self, state, d, v, h):
        z = self._z(state[0], d, h)
        return (z, self.force((z, 0.0), 0.0 * d, v, 0.0))

    def value(self, state):
        return state[1]


def _law(name: str, p: dict, xp, batch):
    if name == "dahl":
        return DahlLaw(p["sigma"], p["f_c"], p["shape"], xp, p["f_c_negative"], p["stribeck_ratio"], p["stribeck_v_s"])
    if name == "maxwell_slip":
        return MaxwellLaw(p["sigma"], p["f_c"], int(np.max(p["n_elements"])), batch)
    if name == "lugre":
        return LuGreLaw(p, xp)
    raise ValueError(f"unknown friction law {name!r}")


# ------------------------------------------------------------------------------------------------
# one servo period of the plant


def rk4_period(law, xp, state, u, dist, p, T, n_sub, act_lag):
    """Integrate the plant over one servo period with ``n_sub`` RK4 steps.

    ``state`` = (x, v, friction state, actuator force); ``u`` the command of this period [N].  With
    ``act_lag`` (τ_a) the motor force relaxes towards ``u`` exactly, else it is ``u`` (ZOH).
    """
    x, v, fz, fa = state
    h = T / n_sub
    minv, b = p["minv"], p["viscous"]
    if act_lag:
        e_half, e_full = math.exp(-0.5 * h / act_lag), math.exp(-h / act_lag)
    for _ in range(n_sub):
        if act_lag:
            f0, fm, f1 = fa, u + (fa - u) * e_half, u + (fa - u) * e_full
        else:
            f0 = fm = f1 = u
        a1 = (f0 + dist - law.force(fz, 0.0 * x, v, 0.0) - b * v) * minv
        x2, v2 = 0.5 * h * v, v + 0.5 * h * a1
        a2 = (fm + dist - law.force(fz, x2, v2, 0.5 * h) - b * v2) * minv
        x3, v3 = 0.5 * h * v2, v + 0.5 * h * a2
        a3 = (fm + dist - law.force(fz, x3, v3, 0.5 * h) - b * v3) * minv
        x4, v4 = h * v3, v + h * a3
        a4 = (f1 + dist - law.force(fz, x4, v4, h) - b * v4) * minv
        dx = (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v_new = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        fz = _advance_friction(law, xp, fz, v, v_new, dx, h)
        v = v_new
        x = x + dx
        fa = f1
    return x, v, fz, fa


def _advance_friction(law, xp, fz, v, v_new, dx, h):
    """The friction state after a substep of displacement ``dx`` from velocity ``v`` to ``v_new``.

    A velocity reversal inside the substep: advance the friction to the extreme (velocity linear in
    time: at s = h v/(v − v'), displacement v s/2) and back, not along the net dx."""
    if xp is SCALAR:
        if v * v_new < 0.0:
            s = h * v / (v - v_new)
            return law.advance(law.advance(fz, 0.5 * v * s, 0.0, s), dx - 0.5 * v * s, v_new, h - s)
        return law.advance(fz, dx, v_new, h)
    rev = v * v_new < 0.0
    s = np.where(rev, h * v / np.where(rev, v - v_new, 1.0), 0.0)
    return law.advance(law.advance(fz, 0.5 * v * s, 0.0 * v, s), dx - 0.5 * v * s, v_new, h - s)


def transmission_force(xp, delta, ddot, p):
    r"""$F_t = k\,\mathrm{dz}(\delta) + c\,\dot\delta\,[|\delta| > \beta]$ [N] of the compliant drive at
    motor-minus-load displacement ``delta`` [m] and its rate ``ddot`` [m/s] (module docstring)."""
    e = xp.maximum(xp.abs(delta) - p["half_gap"], 0.0)
    return p["transmission_stiffness"] * xp.copysign(e, delta) + p["transmission_damping"] * ddot * (e > 0)


def rk4_two_mass_period(law, xp, state, u, dist, p, T, n_sub, act_lag):
    """:func:`rk4_period` for the compliant drive: ``state`` = (x, v, friction state, actuator
    force, x_m, v_m) with (x, v) the load and (x_m, v_m) the motor; the friction state follows the
    load's displacement (module docstring)."""
    x, v, fz, fa, xm, vm = state
    h = T / n_sub
    minv, mminv, b = p["minv"], p["mminv"], p["viscous"]
    if act_lag:
        e_half, e_full = math.exp(-0.5 * h / act_lag), math.exp(-h / act_lag)
    for _ in range(n_sub):
        if act_lag:
            f0, fm, f1 = fa, u + (fa - u) * e_half, u + (fa - u) * e_full
        else:
            f0 = fm = f1 = u
        d0 = xm - x
        ft = transmission_force(xp, d0, vm - v, p)
        am1, al1 = (f0 + dist - ft) * mminv, (ft - law.force(fz, 0.0 * x, v, 0.0) - b * v) * minv
        x2, xm2, v2, vm2 = 0.5 * h * v, 0.5 * h * vm, v + 0.5 * h * al1, vm + 0.5 * h * am1
        ft = transmission_force(xp, d0 + xm2 - x2, vm2 - v2, p)
        am2, al2 = (fm + dist - ft) * mminv, (ft - law.force(fz, x2, v2, 0.5 * h) - b * v2) * minv
        x3, xm3, v3, vm3 = 0.5 * h * v2, 0.5 * h * vm2, v + 0.5 * h * al2, vm + 0.5 * h * am2
        ft = transmission_force(xp, d0 + xm3 - x3, vm3 - v3, p)
        am3, al3 = (fm + dist - ft) * mminv, (ft - law.force(fz, x3, v3, 0.5 * h) - b * v3) * minv
        x4, xm4, v4, vm4 = h * v3, h * vm3, v + h * al3, vm + h * am3
        ft = transmission_force(xp, d0 + xm4 - x4, vm4 - v4, p)
        am4, al4 = (f1 + dist - ft) * mminv, (ft - law.force(fz, x4, v4, h) - b * v4) * minv
        dx = (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        dxm = (h / 6.0) * (vm + 2.0 * vm2 + 2.0 * vm3 + vm4)
        v_new = v + (h / 6.0) * (al1 + 2.0 * al2 + 2.0 * al3 + al4)
        vm = vm + (h / 6.0) * (am1 + 2.0 * am2 + 2.0 * am3 + am4)
        fz = _advance_friction(law, xp, fz, v, v_new, dx, h)
        v, x, xm, fa = v_new, x + dx, xm + dxm, f1
    return x, v, fz, fa, xm, vm


# ------------------------------------------------------------------------------------------------
# the closed loop


def simulate(truths: list[Truth] | Truth, schedules: list[Schedule] | Schedule, seeds: list[int] | int,
             plant_period=None) -> dict[str, Any]:
    """Simulate a batch of closed-loop logs (all with the same friction law and force timing).

    Args:
        truths, schedules, seeds: one per trial (or one each for a single trial).
        plant_period: optional replacement of :func:`rk4_period` with the same signature (the test
            against ``scipy.integrate.solve_ivp`` plugs its own integrator in here).

    Returns:
        dict of arrays (B, n) — or (n,) for a single trial — ``t`` [s] (n,), ``position`` (encoder,
        absolute) [m], ``force`` (logged) [N], ``command`` (absolute) [m], ``true_position`` [m],
        ``velocity`` [m/s], ``friction_force`` [N], ``motor_force`` (what the plant got at t_k) [N],
        ``length`` (samples of each trial: the shorter schedules are padded by holding their last
        move), and ``metadata`` (per trial: ``stage`` and ``truth`` records, strings); a compliant
        drive adds ``motor_position`` (absolute) [m], ``motor_velocity`` [m/s] and
        ``transmission_force`` $F_t$ [N].
    """
    single = isinstance(truths, Truth)
    truths = [truths] if single else list(truths)
    schedules = [schedules] if isinstance(schedules, Schedule) else list(schedules)
    seeds = [seeds] if isinstance(seeds, int) else list(seeds)
    B = len(truths)
    if not (len(schedules) == len(seeds) == B):
        raise ValueError("one schedule and one seed per truth")
    for key in ("friction", "force_timing", "servo_rate", "substeps", "actuator_tau_s", "n_elements", "encoder_side", "load_cell"):
        if len({getattr(t, key) for t in truths}) != 1:
            raise ValueError(f"every trial of a batch must share {key}")
    t0 = truths[0]
    if t0.substeps < 32:
        raise ValueError("substeps must be >= 32")
    if t0.force_timing not in ("zoh", "sampled"):
        raise ValueError(f"force_timing must be 'zoh' or 'sampled', got {t0.force_timing!r}")
    compliant = {t.transmission_stiffness > 0 for t in truths}
    if len(compliant) != 1:
        raise ValueError("every trial of a batch must be rigid, or every one compliant")
    compliant = compliant.pop()
    if any(t.backlash > 0 and t.transmission_stiffness <= 0 for t in truths):
        raise ValueError("backlash needs a transmission_stiffness (the contact's)")
    if compliant and any(t.motor_mass <= 0 for t in truths):
        raise ValueError("a compliant drive needs motor_mass > 0")
    if t0.load_cell and not compliant:
        raise ValueError("load_cell measures the transmission force: it needs a compliant drive")
    if t0.encoder_side not in ("load", "motor"):
        raise ValueError(f"encoder_side must be 'load' or 'motor', got {t0.encoder_side!r}")
    scalar = single or B == 1
    xp = SCALAR if scalar else ARRAY
    batch = None if scalar else B
    p = {f.name: (getattr(t0, f.name) if scalar else np.array([getattr(t, f.name) for t in truths]))
         for f in dataclasses.fields(Truth) if f.name not in ("friction", "force_timing", "encoder_side", "load_cell")}
    p["minv"] = 1.0 / p["mass"]
    p["mminv"] = 1.0 / p["motor_mass"] if compliant else 0.0
    p["half_gap"] = 0.5 * p["backlash"]
    law = _law(t0.friction, p, xp, batch)
    T = 1.0 / t0.servo_rate
    n = int(math.ceil(max(s.t_end for s in schedules) / T))
    t = np.arange(n) * T
    ref, acc = np.empty((B, n)), np.empty((B, n))
    for i, s in enumerate(schedules):
        ref[i], acc[i] = reference(s, t)
    # one stream per trial and signal: a trial's draws do not depend on the batch or its length
    noise = np.stack([np.random.default_rng([sd, 1]).normal(0.0, 1.0, n) for sd in seeds])
    noise *= np.array([tr.force_noise_std for tr in truths])[:, None]
    dist = np.stack([np.random.default_rng([sd, 2]).normal(0.0, 1.0, n) for sd in seeds])
    for i, tr in enumerate(truths):  # AR(1) per servo period with correlation time tau: unit variance
        if tr.disturbance_tau_s > 0:
            phi = math.exp(-T / tr.disturbance_tau_s)
            w = dist[i].copy()
            for k in range(1, n):
                w[k] = phi * w[k - 1] + math.sqrt(1 - phi * phi) * dist[i, k]
            dist[i] = w
        dist[i] = tr.disturbance + tr.disturbance_std * dist[i]
    x0 = np.array([tr.x0 for tr in truths])
    q = np.array([tr.encoder for tr in truths])
    if scalar:
        # Python floats: NumPy scalars would make every operation of the time loop ~5x slower
        ref, acc, noise, dist = (a[0].tolist() for a in (ref, acc, noise, dist))
        x0, q = float(x0[0]), float(q[0])

    def encoder(x):
        xa = x0 + x
        if scalar:
            return q * round(xa / q) if q > 0 else xa
        return np.where(q > 0, np.where(q > 0, q, 1.0) * np.round(xa / np.where(q > 0, q, 1.0)), xa)

    state = (0.0 * x0, 0.0 * x0, law.init(batch), 0.0 * x0) + ((0.0 * x0, 0.0 * x0) if compliant else ())
    integral, prev_e = 0.0 * x0, 0.0 * x0
    kp, kd, ki, ffm = p["kp"], p["kd"], p["ki"], p["ff_mass"]
    lag = t0.actuator_tau_s if t0.force_timing == "sampled" else 0.0
    step = plant_period or (rk4_two_mass_period if compliant else rk4_period)
    shape = (n,) if scalar else (B, n)
    keys = ("position", "force", "true_position", "velocity", "friction_force", "motor_force")
    keys += ("motor_position", "motor_velocity", "transmission_force") if compliant else ()
    out = {k: np.empty(shape) for k in keys}
    if t0.load_cell:  # the cell's own noise: a stream of its own
        cell = np.stack([np.random.default_rng([sd, 3]).normal(0.0, 1.0, n) for sd in seeds])
        cell *= np.array([tr.load_cell_noise_std for tr in truths])[:, None]
        cell = cell[0].tolist() if scalar else cell
    on_motor = t0.encoder_side == "motor"
    for k in range(n):
        x, v, fz, fa = state[:4]
        meas = encoder(state[4] if compliant and on_motor else x)
        r = (ref[k] if scalar else ref[:, k]) + x0
        e = r - meas
        integral = integral + T * ki * e
        u = kp * e + (kd / T) * (e - prev_e) + integral + ffm * (acc[k] if scalar else acc[:, k])
        prev_e = e
        d = dist[k] if scalar else dist[:, k]
        motor = (fa if lag else u)  # instantaneous motor force at t_k (ZOH: the new command)
        out["position"][..., k] = meas
        logged = motor
        if compliant:
            ft = transmission_force(xp, state[4] - x, state[5] - v, p)
            out["motor_position"][..., k] = x0 + state[4]
            out["motor_velocity"][..., k] = state[5]
            out["transmission_force"][..., k] = ft
            if t0.load_cell:
                logged = ft + (cell[k] if scalar else cell[:, k])
        out["force"][..., k] = logged + p["force_offset"] + (noise[k] if scalar else noise[:, k])
        out["true_position"][..., k] = x0 + x
        out["velocity"][..., k] = v
        out["friction_force"][..., k] = law.value(fz)
        out["motor_force"][..., k] = motor
        state = step(law, xp, state, u + (0.0 if lag else d), d if lag else 0.0, p, T, t0.substeps, lag)
    lengths = [int(math.ceil(s.t_end / T)) for s in schedules]
    meta = []
    for tr, s, sd, L in zip(truths, schedules, seeds, lengths):
        meta.append({
            "stage": {"name": "independent simulator (tests/independent_sim.py)",
                      "moving_mass_kg": str(tr.mass if tr.load_cell else tr.mass + (tr.motor_mass if compliant else 0.0)),
                      "encoder_resolution_m": str(tr.encoder), "servo_rate_hz": str(tr.servo_rate),
                      "force_timing": "sampled" if tr.load_cell else tr.force_timing, "source": "tests/independent_sim.py"},
            "truth": {**tr.as_metadata(), "seed": str(sd), "moves": str(len(s.distance))},
        })
    res = {"t": t, "command": (np.asarray(ref) + (x0 if scalar else x0[:, None])), "length": lengths[0] if scalar else np.array(lengths),
           "metadata": meta[0] if scalar else meta, **out}
    return res


def trial(res: dict, i: int | None = None) -> dict[str, Any]:
    """The arrays of trial ``i`` of a batch result, cut to its own length (or the single trial)."""
    if i is None:
        return res
    L = int(res["length"][i])
    out = {k: (v[i, :L] if isinstance(v, np.ndarray) and v.ndim == 2 else v) for k, v in res.items() if k not in ("t", "length", "metadata")}
    out.update(t=res["t"][:L], length=L, metadata=res["metadata"][i])
    return out
