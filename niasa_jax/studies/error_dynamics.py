r"""The paper's error-dynamics simulations (Section V, eqs. 31–38, Figs. 7 and 8).

Two closed-loop models of a stage settling onto a constant target $r$ from rest at $e_0$, with
the NIASA control law (eq. 17)

$$u = \frac{1}{\tau_d}\int_0^t \Big(\frac{d\hat F_r}{dx} + k_P\Big) e\,dt + k_P e + k_D \dot e ,$$

a "true" Dahl friction with stiffness $\sigma^* = \hat\sigma(1+\delta)$ (eq. 29) and the controller's
nominal Dahl model with $\hat\sigma$:

- **massless** (eqs. 15, 35, 36, $F_r = u$, $k_D = 0$): the first-order ODE
  $$\dot e = -\frac{1}{\tau_d}\,\frac{d\hat F_r/dx + k_P}{dF_r/dx + k_P}\,e ;$$
- **with mass** (eq. 3 with eq. 17 — the corrected form of eqs. 37/38, see the erratum below):
  $$m\,\dddot e + k_D\,\ddot e + \Big(\frac{dF_r}{dx} + k_P\Big)\dot e
    + \frac{1}{\tau_d}\Big(\frac{d\hat F_r}{dx} + k_P\Big) e = 0 .$$

**Erratum derivation (eqs. 37/38).** With $e = r - x$ and $r$ constant, $\dot x = -\dot e$ and
$\ddot x = -\ddot e$.  Eq. 3, $m\ddot x + F_r = u$, becomes $-m\ddot e + F_r = u$.  Differentiate once
in time; $\dot F_r = (dF_r/dx)\,\dot x = -(dF_r/dx)\,\dot e$ (chain rule, the Dahl stiffness of the
current branch), and from eq. 17
$\dot u = \tfrac{1}{\tau_d}(d\hat F_r/dx + k_P)e + k_P\dot e + k_D\ddot e$.  So
$-m\dddot e - (dF_r/dx)\dot e = \tfrac{1}{\tau_d}(d\hat F_r/dx + k_P)e + k_P\dot e + k_D\ddot e$,
which is the third-order equation above (every term in N/s).  The printed eqs. 37/38 put
$m\ddot e$ and $k_D\dot e$ (N) beside $(dF_r/dx + k_P)\dot e$ (N/s): one derivative short.  The
state is $(e, \dot e, \ddot e)$; Table I's $\dot e_0 = \ddot e_0 = 0$ (from rest, $u(0) = F_0$, i.e.
integral state $I_0 = F_0 - k_P e_0$) fix it, and $\dddot e_0 = -(d\hat F_r/dx + k_P)e_0/(m\tau_d)$
then follows from the equation (Table I's $\dddot e_0 = 0$ cannot hold for $e_0 \ne 0$; it is not an
independent initial condition of a third-order ODE).

**Friction state: branch form (eqs. 31–34).**  Both frictions are carried as a branch
$(s, e_b, F_b, \hat F_b)$: direction of motion $s = \operatorname{sgn}\dot x$, and the error and the
true and model forces where the branch began.  On a branch, with $\Delta x = -(e - e_b)$,

$$F(e) = sF_C - (sF_C - F_b)\,e^{-\sigma^* s\Delta x/F_C},\qquad
  \frac{dF}{dx} = \sigma^*\Big(1 - \frac{sF_b}{F_C}\Big)e^{-\sigma^* s\Delta x/F_C}$$

(and the same with $\hat\sigma$, $\hat F_b$ for the model): eqs. 31–34 with $(e_0, F_0)$ replaced by
the branch origin.  This is an analytic function of $e$, so classical RK4 keeps its 4th order
*within* a branch: every RK4 stage uses the branch's own direction $s$ (a stage that momentarily
steps past the origin just evaluates the smooth branch function, it never flips the sign).

**Reversals** (end of Section IV-C-3).  After each full RK4 step the velocity $\dot x = -\dot e$
is compared with $s$.  If it changed sign, the reversal instant $\theta h$ inside the step is found by
Illinois regula falsi on $\theta \mapsto s\,\dot x(\mathrm{RK4}(y, \theta h))$ (each trial is one RK4
step of size $\theta h$ from the step start, so the located state is 4th-order accurate); the new
branch starts there with $s \to -s$, $e_b = e(\theta h)$ and $F_b$, $\hat F_b$ = the *old* branches'
values at that point (true and model evaluated separately, each with its own stiffness), and the rest
of the step, $(1-\theta)h$, is an RK4 step on the new branch.  The force is therefore continuous
across the switch while the stiffness jumps (from $\sigma^*(1 - |F|/F_C)$ towards
$\sigma^*(1 + |F|/F_C)$); splitting the step at the jump keeps RK4's 4th order through reversals.
At most one reversal per step is resolved, which holds for the default step (ringing periods are
above 1 ms, the step is 10 µs).  In the massless model $\dot e$ has the sign of $-e$ and $e$ never
crosses 0 in finite time, so no reversal happens from rest; the same code would handle one.

An independent check is :func:`simulate_direct`: eq. 3 + eq. 17 in physical states
$(x, \dot x, I, F, \hat F)$ with the continuous Dahl ODE $\dot F = \sigma^*(\dot x - |\dot x|F/F_C)$
integrated by RK4 as an ordinary state.  That is simple and exact in the limit, but the right side
has a kink at $\dot x = 0$ (and $d\hat F/dx$ in $\dot I$ jumps there), so its order drops at
reversals; the branch form with step splitting does not.

Units: SI throughout (m, s, N, N/m); the result dictionaries report ms and nm.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import NiasaError, require

Array = Any  # a jax.Array, or NumPy arrays and Python numbers where a function takes them


class TableI(NamedTuple):
    """Table I of the paper, SI units.  Every field is a pytree leaf (float or array)."""

    m: float = 1.5  # moving mass [kg]
    sigma_hat: float = 8e6  # nominal initial contact stiffness σ̂ [N/m] (8 N/µm)
    f_c: float = 1.0  # Coulomb level F_C [N]
    k_p: float = 8e5  # proportional gain [N/m] (0.8 N/µm)
    k_d: float = 850.0  # derivative gain [N·s/m] (8.5e-4 N·s/µm)
    tau_d: float = 4e-3  # design time constant τ_d [s]
    e0: float = 62.5e-9  # initial error [m]
    edot0: float = 0.0  # initial error rate [m/s]
    eddot0: float = 0.0  # initial error acceleration [m/s²]
    f0: float = 0.0  # initial true friction force F_0 [N]
    f0_hat: float = 0.0  # initial model friction force F̂_0 [N]


class Branch(NamedTuple):
    """Current Dahl branch of the true and the model friction (eqs. 31–34 with a moving origin)."""

    s: Array  # direction of motion sgn(ẋ) on this branch, ±1 [-]
    e_b: Array  # error where the branch began [m]
    f_b: Array  # true friction force at the branch origin [N]
    fh_b: Array  # model friction force at the branch origin [N]


class Metrics(NamedTuple):
    """Per-trajectory summaries accumulated in the scan carry (no trace needed)."""

    n_cross: Array  # number of zero crossings of e [-]
    n_rev: Array  # number of velocity reversals (branch switches) [-]
    overshoot: Array  # largest excursion past the target, max(−sgn(e0)·e, 0) [m]
    max_abs_e: Array  # largest |e| [m]
    max_growth: Array  # largest one-step increase of |e|, max(|e_{k+1}| − |e_k|, 0) [m]
    e_end: Array  # e at the latest sample [m]
    t_enter: Array  # (n_tol,) time e last entered |e| <= tol, interpolated [s]
    outside: Array  # (n_tol,) bool, |e| > tol at the current sample
    finite: Array  # bool, state stayed finite


class Carry(NamedTuple):
    y: Array  # (1,) massless: (e,); (3,) with mass: (e, ė, ë) [m, m/s, m/s²]
    br: Branch
    t: Array  # time at the start of the step [s]
    metrics: Metrics


class Trace(NamedTuple):
    """Samples at t = 0, h, 2h, …  (length n_steps + 1)."""

    t: Array  # [s]
    e: Array  # [m]
    edot: Array  # [m/s]
    force: Array  # true friction force F_r [N]
    force_hat: Array  # model friction force F̂_r [N]
    s: Array  # branch direction sgn(ẋ) [-]
    e_b: Array  # error at the current branch origin (last reversal) [m]


# ----------------------------------------------------------------------------- branch friction


def branch_force(e: Array, e_b: Array, f_b: Array, s: Array, sigma: Array, f_c: Array):
    r"""Force and stiffness on a Dahl branch (eqs. 31–34): returns ``(F, dF/dx)``.

    $F = F_b + (sF_C - F_b)(1 - e^{-a})$, $dF/dx = \sigma(1 - sF_b/F_C)e^{-a}$,
    $a = \sigma s\,\Delta x / F_C$, $\Delta x = -(e - e_b)$.  Smooth in ``e`` (also for $a < 0$).
    """
    a = sigma * s * (e_b - e) / f_c
    decay = jnp.exp(-a)
    force = f_b + (s * f_c - f_b) * (-jnp.expm1(-a))
    stiff = sigma * (1.0 - s * f_b / f_c) * decay
    return force, stiff


def _frictions(e: Array, br: Branch, p: TableI, delta: Array):
    f, k = branch_force(e, br.e_b, br.f_b, br.s, p.sigma_hat * (1.0 + delta), p.f_c)
    fh, kh = branch_force(e, br.e_b, br.fh_b, br.s, p.sigma_hat, p.f_c)
    return f, k, fh, kh


def rhs(y: Array, br: Branch, p: TableI, delta: Array, mass: bool) -> Array:
    r"""Right side of the massless (eq. 35/36) or corrected with-mass (eq. 37/38) error dynamics."""
    e = y[0]
    _, k, _, kh = _frictions(e, br, p, delta)
    if not mass:
        return jnp.stack([-(kh + p.k_p) / (k + p.k_p) * e / p.tau_d])
    edot, eddot = y[1], y[2]
    ejerk = -(p.k_d * eddot + (k + p.k_p) * edot + (kh + p.k_p) * e / p.tau_d) / p.m
    return jnp.stack([edot, eddot, ejerk])


def rk4(y: Array, br: Branch, h: Array, p: TableI, delta: Array, mass: bool) -> Array:
    """One classical 4th-order Runge–Kutta step of size ``h`` [s] on a fixed branch."""
    f = partial(rhs, br=br, p=p, delta=delta, mass=mass)
    k1 = f(y)
    k2 = f(y + 0.5 * h * k1)
    k3 = f(y + 0.5 * h * k2)
    k4 = f(y + h * k3)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _xdot(y: Array, br: Branch, p: TableI, delta: Array, mass: bool) -> Array:
    """Stage velocity ẋ = −ė (for the massless model ė comes from the ODE itself)."""
    edot = y[1] if mass else rhs(y, br, p, delta, mass)[0]
    return -edot


def initial_state(p: TableI, mass: bool) -> tuple[Array, Branch]:
    """Initial ``(y, branch)`` from Table I; the first branch starts at (e0, F0, F̂0).

    Direction of the first branch: that of ẋ0 = −ė0 if ė0 != 0, else towards the target (sgn e0):
    from rest the integral term (eq. 17) pushes the stage towards the target.
    """
    e0 = jnp.asarray(p.e0, float)
    edot0 = jnp.asarray(p.edot0, float)
    if mass:
        y = jnp.stack([e0, edot0, jnp.asarray(p.eddot0, float)])
    else:
        y = jnp.stack([e0])
    towards = jnp.where(e0 >= 0, 1.0, -1.0)
    s = jnp.where(edot0 != 0, -jnp.sign(edot0), towards) if mass else towards
    br = Branch(s=s, e_b=e0, f_b=jnp.asarray(p.f0, float), fh_b=jnp.asarray(p.f0_hat, float))
    return y, br


def step(carry: Carry, p: TableI, delta: Array, h: Array, tol: Array, mass: bool, n_root: int = 8) -> Carry:
    """Advance one fixed step ``h``, resolving at most one velocity reversal inside it."""
    y, br, t, mt = carry
    y_full = rk4(y, br, h, p, delta, mass)
    g0 = br.s * _xdot(y, br, p, delta, mass)
    g1 = br.s * _xdot(y_full, br, p, delta, mass)
    rev = g1 < 0

    def g(theta):
        return br.s * _xdot(rk4(y, br, theta * h, p, delta, mass), br, p, delta, mass)

    # Illinois regula falsi on [0, 1]; harmless dummy bracket when there is no reversal.
    lo, hi = jnp.zeros_like(h), jnp.ones_like(h)
    glo = jnp.where(rev, jnp.maximum(g0, 0.0), 1.0)
    ghi = jnp.where(rev, g1, -1.0)
    def illinois(_, c):
        lo, hi, glo, ghi, side, _theta = c
        denom = jnp.where(ghi - glo == 0, -1.0, ghi - glo)
        theta = jnp.clip((lo * ghi - hi * glo) / denom, lo, hi)
        gm = g(theta)
        pos = gm > 0
        # Illinois: halve the stale end's value when the same end moves twice in a row.
        ghi = jnp.where(pos & (side > 0), 0.5 * ghi, ghi)
        glo = jnp.where(~pos & (side < 0), 0.5 * glo, glo)
        lo, glo = jnp.where(pos, theta, lo), jnp.where(pos, gm, glo)
        hi, ghi = jnp.where(pos, hi, theta), jnp.where(pos, ghi, gm)
        return lo, hi, glo, ghi, jnp.where(pos, 1.0, -1.0), theta

    c = (lo, hi, glo, ghi, jnp.zeros_like(h), 0.5 * jnp.ones_like(h))
    theta = jax.lax.fori_loop(0, n_root, illinois, c)[-1]
    theta = jnp.where(rev, theta, 1.0)
    y_r = rk4(y, br, theta * h, p, delta, mass)
    f_r, _, fh_r, _ = _frictions(y_r[0], br, p, delta)
    br_new = Branch(s=-br.s, e_b=y_r[0], f_b=f_r, fh_b=fh_r)
    y_split = rk4(y_r, br_new, (1.0 - theta) * h, p, delta, mass)

    y1 = jnp.where(rev, y_split, y_full)
    br1 = jax.tree_util.tree_map(lambda a, b: jnp.where(rev, a, b), br_new, br)
    t1 = t + h

    # Metrics at the new sample.
    e_prev, e1 = y[0], y1[0]
    a_prev, a1 = jnp.abs(e_prev), jnp.abs(e1)
    sgn0 = jnp.where(p.e0 >= 0, 1.0, -1.0)
    entering = mt.outside & (a1 <= tol)
    frac = jnp.clip((a_prev - tol) / jnp.where(a_prev == a1, 1.0, a_prev - a1), 0.0, 1.0)
    t_enter = jnp.where(entering, t + frac * h, mt.t_enter)
    mt1 = Metrics(
        n_cross=mt.n_cross + (jnp.sign(e1) * jnp.sign(e_prev) < 0),
        n_rev=mt.n_rev + rev,
        overshoot=jnp.maximum(mt.overshoot, -sgn0 * e1),
        max_abs_e=jnp.maximum(mt.max_abs_e, a1),
        max_growth=jnp.maximum(mt.max_growth, a1 - a_prev),
        e_end=e1,
        t_enter=t_enter,
        outside=a1 > tol,
        finite=mt.finite & jnp.all(jnp.isfinite(y1)),
    )
    return Carry(y=y1, br=br1, t=t1, metrics=mt1)


def _sample(carry: Carry, p: TableI, delta: Array, mass: bool):
    y, br = carry.y, carry.br
    f, _, fh, _ = _frictions(y[0], br, p, delta)
    edot = y[1] if mass else rhs(y, br, p, delta, mass)[0]
    return (carry.t, y[0], edot, f, fh, br.s, br.e_b)


def initial_carry(p: TableI, tol: Array, mass: bool) -> Carry:
    """Scan carry at t = 0: :func:`initial_state` plus empty metrics for tolerances ``tol`` [m]."""
    tol = jnp.asarray(tol, float)
    y0, br0 = initial_state(p, mass)
    a0 = jnp.abs(y0[0])
    mt0 = Metrics(
        n_cross=jnp.array(0),
        n_rev=jnp.array(0),
        overshoot=jnp.array(0.0),
        max_abs_e=a0,
        max_growth=jnp.array(0.0),
        e_end=y0[0],
        t_enter=jnp.zeros_like(tol),
        outside=a0 > tol,
        finite=jnp.array(True),
    )
    return Carry(y=y0, br=br0, t=jnp.array(0.0), metrics=mt0)


@partial(jax.jit, static_argnames=("n_steps", "mass", "keep_trace"))
def simulate(
    p: TableI,
    delta: Array,
    n_steps: int,
    dt: Array = 1e-5,
    tol: Array = jnp.array([1e-9]),
    mass: bool = True,
    keep_trace: bool = True,
) -> tuple[Trace | None, Metrics]:
    r"""Simulate one case (one δ, one $\tau_d$ = ``p.tau_d``) with RK4 in a single ``lax.scan``.

    Args:
      p: :class:`TableI` parameters (SI).
      delta: stiffness uncertainty δ of the true friction, $\sigma^* = \hat\sigma(1+\delta)$ (eq. 29).
      n_steps: number of fixed steps (static).
      dt: step [s].  Default 10 µs: $\omega h \approx 0.046$ for the fastest pre-rolling resonance
        of Table I's range, $\sqrt{2\sigma^*/m}$ with $\sigma^* = 16$ N/µm ($\approx 4.6$ krad/s), and
        $h/\tau_d = 2.5\cdot10^{-3}$; RK4's local error $\sim(\omega h)^5/120$.
      tol: tolerances [m] whose last entry time is tracked in the carry (settling).
      mass: corrected eq. 37/38 (True) or massless eq. 35/36 (False).
      keep_trace: also return the :class:`Trace` (else ``None``: only the metrics).
    Returns:
      ``(trace, metrics)``; ``metrics.t_enter[j]`` is a settling time only where
      ``~metrics.outside[j]`` (see :func:`metrics_settling_ms`).
    """
    dt = jnp.asarray(dt, float)
    delta = jnp.asarray(delta, float)
    tol = jnp.asarray(tol, float)
    c0 = initial_carry(p, tol, mass)

    def body(c, _):
        c1 = step(c, p, delta, dt, tol, mass)
        return c1, (_sample(c1, p, delta, mass) if keep_trace else None)

    c_end, ys = jax.lax.scan(body, c0, None, length=n_steps)
    if not keep_trace:
        return None, c_end.metrics
    first = _sample(c0, p, delta, mass)
    trace = Trace(*[jnp.concatenate([jnp.atleast_1d(a), b]) for a, b in zip(first, ys)])
    return trace, c_end.metrics


@partial(jax.jit, static_argnames=("n_steps", "mass", "keep_trace"))
def simulate_batch(
    p: TableI,
    deltas: Array,
    taus: Array,
    n_steps: int,
    dt: float = 1e-5,
    tol: Array = jnp.array([1e-9]),
    mass: bool = True,
    keep_trace: bool = True,
):
    """:func:`simulate` vmapped over δ (axis 0) and τ_d [s] (axis 1): outputs shaped (nδ, nτ, …)."""

    def one(delta, tau):
        return simulate(p._replace(tau_d=tau), delta, n_steps, dt, tol, mass, keep_trace)

    f = jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None))
    return f(jnp.asarray(deltas, float), jnp.asarray(taus, float))


# ----------------------------------------------------------------------------- direct eq. 3 + 17


class DirectState(NamedTuple):
    x: Array  # position relative to the target, x − r = −e [m]
    v: Array  # velocity ẋ [m/s]
    i: Array  # integral term of eq. 17, I = (1/τ_d)∫(dF̂/dx + k_P)e dt [N]
    f: Array  # true Dahl friction force [N]
    fh: Array  # model Dahl friction force [N]


def direct_rhs(z: DirectState, p: TableI, delta: Array) -> DirectState:
    r"""Eq. 3 with the eq. 17 controller and the continuous Dahl ODE (eq. 2, $i = 1$).

    $m\ddot x = u - F$, $u = I + k_P e + k_D\dot e$, $\dot I = (\hat k + k_P)e/\tau_d$ with
    $\hat k = \hat\sigma(1 - \operatorname{sgn}(\dot x)\hat F/F_C)$, $\dot F = \sigma^*(\dot x - |\dot x|F/F_C)$,
    $\dot{\hat F} = \hat\sigma(\dot x - |\dot x|\hat F/F_C)$, $e = -x$, $\dot e = -\dot x$.
    """
    e, edot = -z.x, -z.v
    sig = p.sigma_hat * (1.0 + delta)
    u = z.i + p.k_p * e + p.k_d * edot
    kh = p.sigma_hat * (1.0 - jnp.sign(z.v) * z.fh / p.f_c)
    return DirectState(
        x=z.v,
        v=(u - z.f) / p.m,
        i=(kh + p.k_p) * e / p.tau_d,
        f=sig * (z.v - jnp.abs(z.v) * z.f / p.f_c),
        fh=p.sigma_hat * (z.v - jnp.abs(z.v) * z.fh / p.f_c),
    )


def direct_initial(p: TableI) -> DirectState:
    """Rest at e0 with ë0 = 0: u(0) = F_0, so I_0 = F_0 − k_P e_0 − k_D ė_0 − m ë_0."""
    e0 = jnp.asarray(p.e0, float)
    return DirectState(
        x=-e0,
        v=-jnp.asarray(p.edot0, float),
        i=p.f0 - p.k_p * e0 - p.k_d * p.edot0 - p.m * p.eddot0,
        f=jnp.asarray(p.f0, float),
        fh=jnp.asarray(p.f0_hat, float),
    )


@partial(jax.jit, static_argnames=("n_steps",))
def simulate_direct(p: TableI, delta: Array, n_steps: int, dt: Array = 1e-5) -> tuple[Array, Array]:
    """RK4 on :func:`direct_rhs` in one ``lax.scan``; returns ``(t [s], e [m])`` of length n+1."""
    dt = jnp.asarray(dt, float)

    def body(z, _):
        f = partial(direct_rhs, p=p, delta=delta)
        add = lambda a, b, c: jax.tree_util.tree_map(lambda u, w: u + c * w, a, b)  # noqa: E731
        k1 = f(z)
        k2 = f(add(z, k1, 0.5 * dt))
        k3 = f(add(z, k2, 0.5 * dt))
        k4 = f(add(z, k3, dt))
        z1 = jax.tree_util.tree_map(lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4), z, k1, k2, k3, k4)
        return z1, -z1.x

    z0 = direct_initial(p)
    _, es = jax.lax.scan(body, z0, None, length=n_steps)
    t = dt * jnp.arange(n_steps + 1)
    return t, jnp.concatenate([jnp.atleast_1d(-z0.x), es])


# ----------------------------------------------------------------------------- host-side metrics


def settling_ms(t: np.ndarray, e: np.ndarray, tol: float) -> float | None:
    """Settling time [ms] of a trace: time after which |e| <= ``tol`` [m] for the rest of the record.

    The entry is linearly interpolated between the last sample outside and the next one inside.
    ``0.0`` if |e| never leaves the band; ``None`` if the last sample is outside (not settled
    within the horizon) or the trace is not finite.
    """
    t = np.asarray(t, float)
    a = np.abs(np.asarray(e, float))
    if not np.all(np.isfinite(a)) or a[-1] > tol:
        return None
    out = np.nonzero(a > tol)[0]
    if out.size == 0:
        return 0.0
    k = out[-1]
    frac = (a[k] - tol) / (a[k] - a[k + 1])
    return float(1e3 * (t[k] + frac * (t[k + 1] - t[k])))


def metrics_settling_ms(mt: Metrics) -> np.ndarray:
    """Settling times [ms] from carry metrics; NaN where not settled (or non-finite)."""
    t_enter = np.asarray(mt.t_enter, float)
    ok = ~np.asarray(mt.outside) & np.asarray(mt.finite)[..., None]
    return np.where(ok, 1e3 * t_enter, np.nan)


def _key(v) -> str:
    return v if isinstance(v, str) else f"{float(v):g}"


def _none(x: float) -> float | None:
    return None if (x is None or not math.isfinite(x)) else float(x)


def error_dynamics_results(
    deltas: Sequence[str | float],
    tau_ms: float | str,
    tolerances_nm: Sequence[str | float],
    horizon_ms: float | None = None,
    p: TableI = TableI(),
    dt: float = 1e-5,
) -> dict:
    """Settling times of Figs. 7 and 8 (massless and with mass) for each δ and tolerance.

    Args:
      deltas: δ values; strings are kept verbatim as keys (e.g. ``"-0.5"``).
      tau_ms: design time constant τ_d [ms].
      tolerances_nm: settling tolerances [nm]; keys as given.
      horizon_ms: simulated horizon [ms].  ``None``: start at max(40 ms, 12 τ_d) and double
        (cap 2 s) until every case has settled to min(1 nm, smallest tolerance) before half the
        horizon.
      p, dt: parameters (Table I) and RK4 step [s].
    Returns:
      ``{"tau_ms": τ, "massless": {δ: {tol: ms or None}}, "with_mass": {...}}`` (exactly these
      keys; ``None`` = not settled within the horizon).  For Table I and τ_d = 4 ms the automatic
      horizon is 192 ms (δ = −0.5 with mass settles to 1 nm at 52.6 ms).
    """
    try:
        d_vals = [float(d) for d in deltas]
        tol_vals = [float(x) for x in tolerances_nm]
        tau = float(tau_ms)
    except (TypeError, ValueError) as exc:
        raise NiasaError(f"error_dynamics_results: deltas, tau_ms and tolerances must be numbers ({exc})") from None
    require(len(d_vals) > 0 and len(tol_vals) > 0, "error_dynamics_results: need at least one delta and one tolerance")
    require(all(d > -1 for d in d_vals), "error_dynamics_results: every delta must be > -1 (σ(1+δ) > 0)")
    require(all(x > 0 for x in tol_vals), "error_dynamics_results: tolerances_nm must be > 0")
    require(tau > 0, "error_dynamics_results: tau_ms must be > 0")
    require(horizon_ms is None or float(horizon_ms) > 0, "error_dynamics_results: horizon_ms must be > 0")
    tol_list = sorted(set(tol_vals + [1.0]))  # nm; 1 nm always tracked for the horizon rule
    tol_m = jnp.asarray(tol_list, float) * 1e-9
    p = p._replace(tau_d=tau * 1e-3)

    horizon = float(horizon_ms) * 1e-3 if horizon_ms is not None else max(0.04, 12 * p.tau_d)
    cap = 2.0
    while True:
        n = int(math.ceil(horizon / dt))
        res = {}
        done = True
        for name, mass in (("massless", False), ("with_mass", True)):
            _, mt = simulate_batch(p, jnp.asarray(d_vals), jnp.asarray([p.tau_d]), n, dt, tol_m, mass, keep_trace=False)
            st = metrics_settling_ms(mt)[:, 0, :]  # (nδ, n_tol)
            res[name] = st
            check = st[:, : tol_list.index(min(1.0, min(tol_vals))) + 1]
            done &= bool(np.all(np.isfinite(check)) and np.all(check <= 0.5e3 * horizon))
        if horizon_ms is not None or done or horizon >= cap:
            break
        horizon = min(2 * horizon, cap)

    out: dict = {"tau_ms": tau_ms if isinstance(tau_ms, (int, float)) else tau}
    for name in ("massless", "with_mass"):
        out[name] = {
            _key(d): {_key(tl): _none(res[name][i, tol_list.index(float(tl))]) for tl in tolerances_nm}
            for i, d in enumerate(deltas)
        }
    return out


def massless_stability(
    deltas: Array, tau_d: float = 4e-3, horizon: float = 0.1, p: TableI = TableI(), dt: float = 1e-5
) -> dict:
    r"""Robust stability of the massless loop over δ (Lyapunov condition $-1 < \delta < \infty$).

    Converged means: finite, |e| never grew from one step to the next, no overshoot, and the final
    |e| is below 1e-6·|e0|.  Metrics come from the scan carry (no traces).  Returns NumPy arrays ``delta``, ``final_rel`` (|e(T)|/|e0|),
    ``monotone`` and ``converged``.
    """
    deltas = np.asarray(deltas, float)
    n = int(math.ceil(horizon / dt))
    _, mt = simulate_batch(p, deltas, np.asarray([tau_d]), n, dt, jnp.array([1e-9]), False, keep_trace=False)
    finite = np.asarray(mt.finite)[:, 0]
    monotone = (np.asarray(mt.max_growth)[:, 0] <= 0) & finite
    final_rel = np.where(finite, np.abs(np.asarray(mt.e_end)[:, 0]) / abs(p.e0), np.inf)
    converged = monotone & (final_rel < 1e-6) & (np.asarray(mt.overshoot)[:, 0] <= 0)
    return {"delta": deltas, "final_rel": final_rel, "monotone": monotone, "converged": converged}


def ringing_map(
    deltas: Array, taus: Array, horizon: float = 0.4, p: TableI = TableI(), dt: float = 1e-5, tol_nm: float = 1.0
) -> dict:
    """With-mass behaviour over δ × τ_d [s]: zero crossings, overshoot, settling, divergence.

    ``status``: 0 = settles without crossing the target, 1 = rings (e crosses 0), 2 = not settled
    to ``tol_nm`` within the horizon, 3 = diverged (non-finite or |e| > 10|e0|).  Arrays are
    shaped (nδ, nτ).
    """
    deltas = np.asarray(deltas, float)
    taus = np.asarray(taus, float)
    n = int(math.ceil(horizon / dt))
    _, mt = simulate_batch(p, deltas, taus, n, dt, jnp.array([tol_nm * 1e-9]), True, keep_trace=False)
    return ringing_summary(mt, deltas, taus, horizon, tol_nm, p.e0)


def ringing_summary(mt: Metrics, deltas: Array, taus: Array, horizon: float, tol_nm: float, e0: float, k_tol: int = 0) -> dict:
    """The :func:`ringing_map` dictionary from batched carry metrics (tolerance column ``k_tol``)."""
    crossings = np.asarray(mt.n_cross)
    overshoot_nm = 1e9 * np.asarray(mt.overshoot)
    settle = metrics_settling_ms(mt)[..., k_tol]
    diverged = ~np.asarray(mt.finite) | (np.asarray(mt.max_abs_e) > 10 * abs(e0))
    status = np.where(diverged, 3, np.where(np.isnan(settle), 2, np.where(crossings > 0, 1, 0)))
    return {
        "delta": np.asarray(deltas, float),
        "tau_ms": 1e3 * np.asarray(taus, float),
        "zero_crossings": crossings,
        "reversals": np.asarray(mt.n_rev),
        "overshoot_nm": overshoot_nm,
        "settling_ms": settle,
        "diverged": diverged,
        "status": status,
        "horizon_ms": 1e3 * horizon,
        "tol_nm": tol_nm,
    }


def robust_stability_results(
    deltas: Sequence[float] | None = None,
    tau_ms: Sequence[float] | None = None,
    massless_tau_ms: float = 4.0,
    horizon_ms: float = 400.0,
    p: TableI = TableI(),
    dt: float = 1e-5,
) -> dict:
    """JSON-ready robust-stability study: massless convergence over δ, with-mass map over δ × τ_d.

    Defaults: δ on (−1, 10] (−0.95 … 10, 16 values), τ_d = 1 … 20 ms (8 values), horizon 400 ms.
    ``None`` entries mark "not settled".
    """
    delta_arr = np.asarray(
        deltas if deltas is not None else [-0.95, -0.9, -0.75, -0.5, -0.25, 0, 0.25, 0.5, 1, 1.5, 2, 3, 4, 6, 8, 10], float
    )
    taus_ms = np.asarray(tau_ms if tau_ms is not None else [1, 2, 3, 4, 6, 8, 12, 20], float)
    require(bool(np.all(delta_arr > -1)), "robust_stability_results: every delta must be > -1")
    require(bool(np.all(taus_ms > 0)), "robust_stability_results: tau_ms must be > 0")
    ml = massless_stability(delta_arr, massless_tau_ms * 1e-3, horizon=min(horizon_ms, 40 * massless_tau_ms) * 1e-3, p=p, dt=dt)
    rm = ringing_map(delta_arr, taus_ms * 1e-3, horizon=horizon_ms * 1e-3, p=p, dt=dt)
    lst = lambda a: [[_none(float(v)) for v in row] for row in a]  # noqa: E731
    return {
        "massless": {
            "tau_ms": massless_tau_ms,
            "delta": delta_arr.tolist(),
            "final_rel_error": ml["final_rel"].tolist(),
            "monotone": ml["monotone"].tolist(),
            "converged": ml["converged"].tolist(),
        },
        "with_mass": {
            "delta": delta_arr.tolist(),
            "tau_ms": taus_ms.tolist(),
            "horizon_ms": horizon_ms,
            "tol_nm": rm["tol_nm"],
            "zero_crossings": rm["zero_crossings"].tolist(),
            "reversals": rm["reversals"].tolist(),
            "overshoot_nm": lst(rm["overshoot_nm"]),
            "settling_ms": lst(rm["settling_ms"]),
            "diverged": rm["diverged"].tolist(),
            "status": rm["status"].tolist(),
            "status_legend": {"0": "settles without crossing", "1": "rings", "2": "not settled", "3": "diverged"},
        },
    }
