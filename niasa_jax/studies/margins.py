r"""Gain and phase margins of the servo loop linearised at the nominal plant (issue 23, item 3).

The loop is the one the simulator runs, at the servo rate $T_s$: the encoder is sampled at $t_k$,
the PID computes $u_k$ from $e_k = r_k - x_k$ and the force is held over $[t_k, t_{k+1})$ (or from
$t_{k+1}$ on, with the servo's computational delay, :mod:`niasa_jax.models.servo`):

$$L(z) = C(z)\,H(z)\,P(z)\,z^{-d}, \qquad P(z) = c\,(zI - \Phi)^{-1}\Gamma,$$

with $(\Phi, \Gamma) = $ the plant (:mod:`niasa_jax.models.structure`: rigid mass, modes, two-mass,
current loop) discretised by zero-order hold at $T_s$, and the PID of
:mod:`niasa_jax.models.control.pid` (eqs. 7–12) as it is implemented — backward-rectangle integral
including the current sample, derivative a first difference:

$$C(z) = k_P + \frac{k_D}{T_s}(1 - z^{-1})\,D_f(z) + \frac{T_s k_I}{1 - z^{-1}}, \qquad
D_f(z) = \frac{1 - a}{1 - a z^{-1}},\ a = e^{-2\pi f_d T_s},$$

where the derivative filter $D_f$ is optional (``derivative_filter_hz``; the project's PID has none:
$D_f = 1$), and so is $H(z)$, a filter on the controller output (``PIDLoop.shaping``: low-pass,
notches — the study's ``[shaping]`` filters, :mod:`niasa_jax.models.shaping`, and the loop shaping
of the tuning benchmarks; without them $H = 1$).  Friction, linearised, is a spring to ground of stiffness $k_f = dF_r/dx$ at the friction
contact (``friction_stiffness``: 0 while sliding; in pre-sliding the Dahl tangent
$\sigma(1 - sF/F_C) \in [0, 2\sigma]$ — the plant NIASA meets near a reversal).

**NIASA** (:func:`niasa_margins`) is the same loop with the integral gain of eq. 13 frozen at the
value it takes near a reversal, $k_I = (\hat k + k_P)/\tau_d$ with the nominal model's stiffness
$\hat k = \hat\sigma$ (at $\hat F = 0$; up to $2\hat\sigma$ right at a reversal from a saturated
branch): the second linearisation, whose margins say whether the larger gain rings on this plant.

**Margins**, from the frequency response on a logarithmic grid up to Nyquist, every crossing
refined by bisection on $L$ itself: the phase margin $\mathrm{PM} = |180° + \angle L|$ ($180° + \angle L$
wrapped into [−180°, 180°): the phase, lag or lead, that puts $L$ on −1) at each gain crossover
$|L| = 1$, the smallest reported; the gain margin
$\mathrm{GM} = -20\log_{10}|L|$ at each phase crossover ($\operatorname{Im}L = 0$, $\operatorname{Re}L < 0$),
the smallest positive one (how much the gain may grow) and the negative one closest to 0 (how much
it may shrink: a PID on a double integrator is conditionally stable).  They mean what a control
engineer reads into them only when the closed loop is stable, which is checked independently from
the closed loop's eigenvalues (``stable``).  Host-side NumPy (float64), an acceptance check on a
setting like the tuner's exact checks, not a traced function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..models import structure as S

#: the margins a setting must keep to be accepted (issue 23: "e.g. 6 dB and 30°")
MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 30.0


@partial(jax.jit, static_argnums=0)
def _discrete(config: S.StructureConfig, params: S.StructureParams, ts: Any, k_f: Any) -> tuple[Any, Any, Any]:
    cp = S.continuous(config, params)
    # F_r = k_f x_fric: the friction column of B times the contact's position row.
    a = cp.a + k_f * jnp.outer(cp.b[:, 1], cp.c_friction)
    ad, bd = S.zoh(a, cp.b[:, :1], ts)
    return ad, bd[:, 0], cp.c_encoder


def discrete_plant(config: S.StructureConfig, params: S.StructureParams, servo_period: float,
                   friction_stiffness: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """$(\\Phi, \\Gamma, c)$: command [N] held over the servo period → encoder position [m] (float64)."""
    with jax.enable_x64(True):  # the margins are a float64 computation whatever the global setting
        p64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), params)
        ad, bd, c = _discrete(config, p64, jnp.asarray(servo_period, jnp.float64),
                              jnp.asarray(friction_stiffness, jnp.float64))
        return np.asarray(ad), np.asarray(bd), np.asarray(c)


@dataclass(frozen=True)
class PIDLoop:
    """The controller side of the loop (gains in SI as in :class:`niasa_jax.models.control.PIDParams`)."""

    kp: float  # [N/m]
    ki: float  # [N/(m s)]
    kd: float  # [N s/m]
    servo_period: float  # T_s [s]
    delay: bool = False  # one servo period of computational delay (servo.computational_delay)
    derivative_filter_hz: float | None = None  # first-order filter on the derivative term; None: as the PID (none)
    # a filter H(z) on the controller output (low-pass, notches: loop shaping), (b, a) in powers of
    # z⁻¹ with a[0] = 1, realised in direct form II transposed; None: none (the engine's controllers)
    shaping: tuple[tuple[float, ...], tuple[float, ...]] | None = None


def shaping_response(shaping: tuple[tuple[float, ...], tuple[float, ...]], z: np.ndarray) -> np.ndarray:
    """$H(z) = \\sum_i b_i z^{-i} / \\sum_i a_i z^{-i}$ at the points ``z``."""
    b, a = shaping
    zi = 1.0 / z
    return np.polyval(np.asarray(b, float)[::-1], zi) / np.polyval(np.asarray(a, float)[::-1], zi)


def cascade(*filters: tuple[tuple[float, ...], tuple[float, ...]]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The series connection of filters given as (b, a) in powers of z⁻¹ (polynomial products)."""
    b, a = np.array([1.0]), np.array([1.0])
    for fb, fa in filters:
        b, a = np.convolve(b, fb), np.convolve(a, fa)
    return tuple(b.tolist()), tuple(a.tolist())


def _dfii_t(shaping: tuple[tuple[float, ...], tuple[float, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(A_f, B_f, C_f, D_f) of the filter in direct form II transposed: y = b_0 u + s_1,
    s_i' = b_i u − a_i y + s_{i+1}."""
    b, a = (np.asarray(v, float) for v in shaping)
    if a[0] != 1.0:
        b, a = b / a[0], a / a[0]
    q = max(len(a), len(b)) - 1
    b, a = np.pad(b, (0, q + 1 - len(b))), np.pad(a, (0, q + 1 - len(a)))
    af = np.zeros((q, q))
    cf = np.zeros(q)
    if q:
        af[:, 0] = -a[1:]
        af[:-1, 1:] += np.eye(q - 1)
        cf[0] = 1.0
    return af, b[1:] - a[1:] * b[0], cf, float(b[0])


def pid_response(loop: PIDLoop, z: np.ndarray) -> np.ndarray:
    """$C(z)\\,z^{-d}$ at the points ``z`` (complex)."""
    zi = 1.0 / z
    d = (loop.kd / loop.servo_period) * (1.0 - zi)
    if loop.derivative_filter_hz is not None:
        a = math.exp(-2.0 * math.pi * loop.derivative_filter_hz * loop.servo_period)
        d = d * (1.0 - a) / (1.0 - a * zi)
    c = loop.kp + d + loop.servo_period * loop.ki / (1.0 - zi)
    if loop.shaping is not None:
        c = c * shaping_response(loop.shaping, z)
    return c * zi if loop.delay else c


def plant_response(plant: tuple[np.ndarray, np.ndarray, np.ndarray], z: np.ndarray) -> np.ndarray:
    """$P(z) = c(zI - \\Phi)^{-1}\\Gamma$ at the points ``z`` (complex)."""
    phi, gamma, c = plant
    n = phi.shape[0]
    m = z[:, None, None] * np.eye(n)[None] - phi[None]
    return np.linalg.solve(m, np.broadcast_to(gamma.astype(complex), (len(z), n))[..., None])[..., 0] @ c


def closed_loop_matrix(plant: tuple[np.ndarray, np.ndarray, np.ndarray], loop: PIDLoop) -> np.ndarray:
    """The closed loop's state matrix (r = 0), state [plant s, I_{k-1}, e_{k-1}, (d_{k-1}), (u_{k-1}), (shaping filter)]."""
    phi, gamma, c = plant
    n = phi.shape[0]
    filt = loop.derivative_filter_hz is not None
    ni, ne, nd = n, n + 1, n + 2
    nu = n + 2 + int(filt)
    shp = _dfii_t(loop.shaping) if loop.shaping is not None else None
    nf = nu + int(loop.delay)
    size = nf + (len(shp[2]) if shp is not None else 0)
    e_row = np.zeros(size)
    e_row[:n] = -c  # e_k = −x_k
    i_row = np.zeros(size)
    i_row[ni] = 1.0
    i_row += loop.servo_period * loop.ki * e_row  # I_k
    de = e_row.copy()
    de[ne] -= 1.0  # e_k − e_{k−1}
    d_row = (loop.kd / loop.servo_period) * de
    if filt:
        a = math.exp(-2.0 * math.pi * float(loop.derivative_filter_hz) * loop.servo_period)  # type: ignore[arg-type]
        d_row = (1.0 - a) * d_row
        d_row[nd] += a
    u_row = loop.kp * e_row + d_row + i_row
    out = np.zeros((size, size))
    if shp is not None:  # the filter between the PID and the plant: u_out = C_f s_f + D_f u, s_f' = A_f s_f + B_f u
        af, bf, cf, df = shp
        q = len(cf)
        out[nf:, nf:] = af
        out[nf:] += np.outer(bf, u_row)
        u_row = df * u_row
        u_row[nf:] += cf
    out[:n, :n] = phi
    if loop.delay:
        out[:n, nu] = gamma  # the force computed last period
        out[nu] = u_row
    else:
        out[:n] += np.outer(gamma, u_row)
    out[ni] = i_row
    out[ne] = e_row
    if filt:
        out[nd] = d_row
    return out


@dataclass(frozen=True)
class Margins:
    gain_margin_db: float  # smallest positive −20 log10|L| at a phase crossover (inf: none)
    gain_margin_hz: float  # where (nan: none)
    lower_gain_margin_db: float  # negative −20 log10|L| closest to 0 at a phase crossover (−inf: none)
    lower_gain_margin_hz: float
    phase_margin_deg: float  # smallest |180° + ∠L| (wrapped) at a gain crossover (inf: none)
    phase_margin_hz: float
    stable: bool  # closed-loop eigenvalues inside the unit circle
    spectral_radius: float  # largest closed-loop eigenvalue modulus
    frequency_hz: np.ndarray  # the grid
    response: np.ndarray  # L on the grid (complex)

    def summary(self) -> dict[str, Any]:
        """The scalars, JSON-ready (None for a margin that does not exist)."""
        fin = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731
        return {"gain_margin_db": fin(self.gain_margin_db), "gain_margin_hz": fin(self.gain_margin_hz),
                "lower_gain_margin_db": fin(self.lower_gain_margin_db), "lower_gain_margin_hz": fin(self.lower_gain_margin_hz),
                "phase_margin_deg": fin(self.phase_margin_deg), "phase_margin_hz": fin(self.phase_margin_hz),
                "stable": bool(self.stable), "spectral_radius": float(self.spectral_radius)}


def _bisect(fun, lo: np.ndarray, hi: np.ndarray, iterations: int = 60) -> np.ndarray:
    """Roots of ``fun`` (vectorised over brackets [lo, hi] with a sign change), in log frequency."""
    a, b = np.log(lo), np.log(hi)
    fa = fun(np.exp(a))
    for _ in range(iterations):
        m = 0.5 * (a + b)
        fm = fun(np.exp(m))
        left = np.sign(fm) == np.sign(fa)
        a, fa = np.where(left, m, a), np.where(left, fm, fa)
        b = np.where(left, b, m)
    return np.exp(0.5 * (a + b))


def margins(plant: tuple[np.ndarray, np.ndarray, np.ndarray], loop: PIDLoop, *, f_min_hz: float = 1.0,
            points: int = 4000) -> Margins:
    """Gain and phase margins of $L = C P z^{-d}$ (module docstring), grid ``points`` log-spaced from
    ``f_min_hz`` to 0.999 of Nyquist."""
    ts = loop.servo_period
    # up to 0.999 Nyquist: at Nyquist itself the ZOH plant has its zero at z = −1, where the
    # response is a cancellation (relative accuracy eps/cos(θ/2))
    f = np.geomspace(f_min_hz, 0.999 * 0.5 / ts, points)

    def resp(fr: np.ndarray) -> np.ndarray:
        z = np.exp(2j * np.pi * fr * ts)
        return pid_response(loop, z) * plant_response(plant, z)

    lg = resp(f)
    # gain crossovers: log|L| changes sign
    g = np.log(np.abs(lg))
    idx = np.nonzero(np.sign(g[:-1]) != np.sign(g[1:]))[0]
    pm, pm_hz = math.inf, math.nan
    if len(idx):
        fc = _bisect(lambda x: np.log(np.abs(resp(x))), f[idx], f[idx + 1])
        # 180° + ∠L wrapped into [−180°, 180°), then its magnitude: the phase (lag or lead) that would
        # put L on −1 at this crossover — a crossover with ∠L = +30° (a phase-stabilised mode, or the
        # friction spring's resonance) is 150° away, not −150°
        pms = np.abs((np.degrees(np.angle(resp(fc))) + 180.0 + 180.0) % 360.0 - 180.0)
        j = int(np.argmin(pms))
        pm, pm_hz = float(pms[j]), float(fc[j])
    # phase crossovers: Im L changes sign where Re L < 0
    im = lg.imag
    idx = np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (lg.real[:-1] < 0) & (lg.real[1:] < 0))[0]
    gm, gm_hz, lgm, lgm_hz = math.inf, math.nan, -math.inf, math.nan
    if len(idx):
        fp = _bisect(lambda x: resp(x).imag, f[idx], f[idx + 1])
        gms = -20.0 * np.log10(np.abs(resp(fp)))
        pos, neg = gms > 0, gms < 0
        if pos.any():
            j = int(np.argmin(np.where(pos, gms, np.inf)))
            gm, gm_hz = float(gms[j]), float(fp[j])
        if neg.any():
            j = int(np.argmax(np.where(neg, gms, -np.inf)))
            lgm, lgm_hz = float(gms[j]), float(fp[j])
    rho = float(np.abs(np.linalg.eigvals(closed_loop_matrix(plant, loop))).max())
    return Margins(gm, gm_hz, lgm, lgm_hz, pm, pm_hz, rho < 1.0, rho, f, lg)


def loop_margins(config: S.StructureConfig, params: S.StructureParams, loop: PIDLoop, *,
                 friction_stiffness: float = 0.0, **grid: Any) -> Margins:
    """:func:`margins` of the PID loop on the plant ``config``/``params`` linearised with ``friction_stiffness`` [N/m]."""
    return margins(discrete_plant(config, params, loop.servo_period, friction_stiffness), loop, **grid)


def niasa_integral_gain(kp: float, tau_d: float, model_stiffness: float) -> float:
    """NIASA's integral gain $k_I = (\\hat k + k_P)/\\tau_d$ [N/(m s)] at the model stiffness $\\hat k$ (eq. 13)."""
    return (model_stiffness + kp) / tau_d


def niasa_margins(config: S.StructureConfig, params: S.StructureParams, *, kp: float, kd: float, tau_d: float,
                  sigma_hat: float, servo_period: float, model_stiffness: float | None = None, delay: bool = False,
                  friction_stiffness: float = 0.0, derivative_filter_hz: float | None = None,
                  shaping: tuple[tuple[float, ...], tuple[float, ...]] | None = None, **grid: Any) -> Margins:
    """The margins of the loop with NIASA's integral gain near a reversal (eq. 13, $\\hat k = \\hat\\sigma$
    unless ``model_stiffness`` says otherwise), frozen: the second linearisation of the module docstring;
    ``shaping``: the output filter of :class:`PIDLoop`."""
    k_hat = sigma_hat if model_stiffness is None else model_stiffness
    loop = PIDLoop(kp, niasa_integral_gain(kp, tau_d, k_hat), kd, servo_period, delay, derivative_filter_hz, shaping)
    return loop_margins(config, params, loop, friction_stiffness=friction_stiffness, **grid)


def refusal(m: Margins, min_gain_db: float = MIN_GAIN_MARGIN_DB, min_phase_deg: float = MIN_PHASE_MARGIN_DEG) -> str | None:
    """Why a setting is not accepted (one line), or None: the closed loop must be stable, the gain
    margin at least ``min_gain_db`` both ways and the phase margin at least ``min_phase_deg``."""
    if not m.stable:
        return f"closed loop unstable (spectral radius {m.spectral_radius:.6f})"
    if m.gain_margin_db < min_gain_db:
        return f"gain margin {m.gain_margin_db:.2f} dB at {m.gain_margin_hz:.1f} Hz is below {min_gain_db:g} dB"
    if -m.lower_gain_margin_db < min_gain_db:
        return (f"lower gain margin {m.lower_gain_margin_db:.2f} dB at {m.lower_gain_margin_hz:.1f} Hz: "
                f"a gain reduction of less than {min_gain_db:g} dB destabilises")
    if m.phase_margin_deg < min_phase_deg:
        return f"phase margin {m.phase_margin_deg:.1f}° at {m.phase_margin_hz:.1f} Hz is below {min_phase_deg:g}°"
    return None
