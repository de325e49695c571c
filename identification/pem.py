r"""Prediction-error fit with an iterated extended Kalman predictor (Ljung, *System Identification*, ch. 7):
the maximum-likelihood fit of a slow (1–2 kHz) log whose logged force carries noise the plant never felt.

State at sample k, scaled so that float64 covariances stay well conditioned (NOTES.md's nanometre
traps): $s_k = (x_k/q,\ v_k/(q f_s),\ F_k,\ w_k)$ — position in encoder counts from the log's first
sample, velocity in counts per period, the friction force [N] and $w_k$, the noise [N] on logged
force sample k.  One servo period is the simulator's own plant
(:func:`niasa_jax.engine.simulate.plant_substep`: velocity Verlet with the friction model's exact
update, the substeps of :func:`identification.simfit._substeps`), driven by what the plant got,
$u_k - u_0 - w_k$ held over the period (``force_timing="zoh"``) or linear from it to
$u_{k+1} - u_0 - n_{k+1}$ (``"sampled"``):

$$s_{k+1} = \Phi(s_k, n_{k+1}; \theta),\qquad w_{k+1} = n_{k+1} \sim N(0, s_n^2),\qquad
y_k = x_k/q + e_k,\ e_k \sim N(0, 1/12).$$

The logged force's white noise enters as an input disturbance (an errors-in-variables model: an
output-error fit driven by $u + n$ is biased, a heavier and stiffer plant, since
$E\lVert y - y_{sim}(u + n)\rVert^2$ contains $s_n^2\lVert G\rVert^2$, which depends on θ).  Linearised
per step (``jax.jacfwd``, at the iterated posterior: :func:`innovations`): $A_k = \partial\Phi/\partial s$,
$g_k = \partial\Phi/\partial n$, process noise $Q_k = s_n^2 g_k g_k^\top$; the measurement update in
Joseph form.  One ``lax.scan`` over the
whole log gives the innovations $\varepsilon_k$ and their variances $S_k$, and the negative
log-likelihood (prediction-error decomposition, the constant dropped)

$$V(\theta) = \tfrac12 \sum_k \big(\log S_k + \varepsilon_k^2 / S_k\big),$$

exact for a linear plant (``tests/test_pem.py`` checks it against the dense Gaussian likelihood).
θ = (log σ, log F_C, log m, b, u_0, log s_n²), each relative to its start.  Minimised by
Fisher scoring with a Levenberg damping: one forward-mode pass (6 tangents) through the scan gives
$\partial\varepsilon_k/\partial\theta$ and $\partial S_k/\partial\theta$, hence the gradient and the
information $\sum_k \partial\varepsilon_k\partial\varepsilon_k^\top/S_k + \tfrac12\,\partial S_k\partial S_k^\top/S_k^2$.  Intervals:
the observed information (the Hessian of V by central differences of its exact gradient, inverse;
the Fisher information where that is not positive definite) and a sandwich $H^{-1}BH^{-1}$ with the
per-move sums of the per-sample scores (moves as clusters).

Model check (MATLAB ``resid``'s two tests, with a known size): under the model the normalised
innovations $\varepsilon_k/\sqrt{S_k}$ are iid N(0, 1), so (1) their Ljung–Box statistic over the
first :data:`WHITENESS_LAGS` lags is χ²(lags), and (2) their regression on lagged causal signals of
the motion (the encoder's last increment, the displacement since the last reversal, lags
1 … :data:`CROSS_LAGS`) gives $\zeta = \hat r^\top(\Phi^\top\Phi)^{-1}\hat r/\hat\sigma_e^2 \sim \chi^2$(lags)
(Ljung, ch. 16.6; the signals use samples before k only, so under the model they are independent
of the innovation).  The quantisation is modelled as white noise of 1/12 count², which it is only
while the force noise dithers the stage over several counts.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from niasa_jax.engine.simulate import PlantState, StageParams, plant_substep
from niasa_jax.models.friction import MODELS as FRICTION_MODELS

#: names of the fitted coordinates θ, in order (σ, F_C, m, s_n² in log space relative to the start)
THETA_NAMES = ("sigma", "f_c", "mass", "viscous", "offset", "noise_var")
#: lags of the innovations' Ljung–Box whiteness statistic
WHITENESS_LAGS = 20
#: lags (1 … this) of each motion signal in the cross-correlation test
CROSS_LAGS = 10
#: logs are padded to a multiple of this many samples (predict-only), so that similar lengths share a compiled scan
PAD_TO = 2048
#: quantisation variance of the encoder [counts²]
QUANTISATION_VAR = 1.0 / 12.0


class PemSpec(NamedTuple):
    """Static structure of one prediction-error problem (hashable: the jit cache key)."""

    model: Any  # friction model (frozen dataclass with params(sigma, f_c), init, update, force; a one-force state)
    substeps: int
    sampled: bool  # force timing "sampled" (linear between samples) instead of zero-order hold


class PemData(NamedTuple):
    """One log, scaled (arrays of length n)."""

    y: jax.Array  # encoder position minus its first sample [counts]
    u: jax.Array  # logged force [N]
    update: jax.Array  # 1.0 where the sample's position is used, 0.0 where it is skipped (predict only)


class PemMaps(NamedTuple):
    """Scales and start values (arrays, so that a new log does not recompile)."""

    p0: jax.Array  # (5,) start σ [N/m], F_C [N], m [kg], b [N s/m], u_0 [N]
    s2_0: jax.Array  # start noise variance s_n² [N²]
    du: jax.Array  # (6,) dp/dθ of the linear coordinates (b, u_0); unused for the log ones
    q: jax.Array  # encoder count [m]
    dt: jax.Array  # servo period [s]
    m0: jax.Array  # (4,) initial state mean (counts, counts/period, N, N)
    P0: jax.Array  # (4, 4) its covariance, except the noise entry (s_n², from θ)


def natural(maps: PemMaps, theta: jax.Array) -> tuple[jax.Array, jax.Array]:
    """θ → (σ, F_C, m, b, u_0) and s_n²."""
    p = jnp.stack([maps.p0[0] * jnp.exp(theta[0]), maps.p0[1] * jnp.exp(theta[1]), maps.p0[2] * jnp.exp(theta[2]),
                   maps.p0[3] + maps.du[3] * theta[3], maps.p0[4] + maps.du[4] * theta[4]])
    return p, maps.s2_0 * jnp.exp(theta[5])


def period(spec: PemSpec, maps: PemMaps, p: jax.Array, s: jax.Array, u_k: jax.Array, u_next: jax.Array,
           n_next: jax.Array) -> jax.Array:
    """One servo period of the scaled state s = (x/q, v/(q f_s), F, w) → s_{k+1}; ``n_next`` the
    noise on logged force sample k + 1 (it becomes w_{k+1}; with ``sampled`` it also drives the
    period's second half).  The friction state is built from F unclipped: an estimate a rounding
    past ±F_C keeps its derivative."""
    model = spec.model
    fparams = model.params(p[0], p[1])
    stage = StageParams(p[2], p[3], jnp.inf, 0.0, 0.0, 0.0)
    v_unit = maps.q / maps.dt
    h = maps.dt / spec.substeps
    a = u_k - p[4] - s[3]  # what the plant got at the period's start
    b = u_next - p[4] - n_next
    fz = model.init(fparams, s[2])._replace(force=s[2])
    st = PlantState(s[0] * maps.q, s[1] * v_unit, fz)

    def sub(i, st):  # a rolled loop: the scan body stays small (its linearisation and the outer θ tangents multiply it)
        ui = a + ((i + 0.5) / spec.substeps) * (b - a) if spec.sampled else a
        return plant_substep(model, fparams, stage, st, ui, h)

    st = jax.lax.fori_loop(0, spec.substeps, sub, st)
    return jnp.stack([st.position / maps.q, st.velocity / v_unit, model.force(fparams, st.friction), n_next])


class FilterCarry(NamedTuple):
    mean: jax.Array  # (4,) predicted state s_{k|k-1}
    cov: jax.Array  # (4, 4) its covariance


#: Gauss–Newton iterations of each step's measurement update (an iterated extended Kalman filter)
IEKF_ITER = 3


def innovations(spec: PemSpec, maps: PemMaps, theta: jax.Array, data: PemData) -> tuple[jax.Array, jax.Array]:
    r"""The iterated extended Kalman predictor over the log: innovations $\varepsilon_k$ [counts] and
    their variances $S_k$ [counts²] (n,) each (ε = 0, S = 1 where the sample is skipped).

    Step k → k + 1 updates $z = (s_k, n_{k+1})$ — the filtered state, the noise of the period's input
    among it, and the next sample's noise — with $y_{k+1} = h(z) + e$, $h = [\Phi(z)]_x$, by
    :data:`IEKF_ITER` Gauss–Newton iterations (Bell and Cathey's iterated EKF): the linearisation
    point moves from the prior, where the plant would have felt the whole logged force, to where
    $y_{k+1}$ says it was.  At 1 kHz the logged force's noise moves the predicted stage by hundreds
    of counts per period, across the pre-rolling branch's direction-dependent stiffness
    (σ(1 ∓ F/F_C)); linearised at the prior (a plain EKF) the innovations were far from white even
    on the model's own data.  ε and S are those of the last linearisation:
    $\varepsilon = y - h(z_i) - J(\bar z - z_i)$, $S = J P_z J^\top + 1/12$ (for a linear plant
    the Kalman filter's, exactly); $s_{k+1} = \Phi(z^*)$ (to first order from the last iterate),
    $P_{k+1} = A P_{z|y} A^\top$ with $A = \partial\Phi/\partial z$ and the Joseph-form
    posterior $P_{z|y}$."""
    p, s2 = natural(maps, theta)
    R = QUANTISATION_VAR
    I5 = jnp.eye(5)

    def phi(z, u, u_next):
        out = period(spec, maps, p, z[:4], u, u_next, z[4])
        return out, out

    def body(carry: FilterCarry, inp):
        y, u, u_next, upd = inp
        m, P = carry
        mz = jnp.concatenate([m, jnp.zeros(1)])
        Pz = jnp.zeros((5, 5)).at[:4, :4].set(P).at[4, 4].set(s2)
        z = mz
        for _ in range(IEKF_ITER):
            Jf, ph = jax.jacfwd(phi, has_aux=True)(z, u, u_next)
            J = Jf[0]
            S = J @ Pz @ J + R
            K = Pz @ J / S * upd
            eps = y - ph[0] - J @ (mz - z)
            z_last, z = z, mz + K * eps
        m_next = ph + Jf @ (z - z_last)
        IKJ = I5 - jnp.outer(K, J)
        Pz = IKJ @ Pz @ IKJ.T + R * jnp.outer(K, K)
        P_next = Jf @ Pz @ Jf.T
        P_next = 0.5 * (P_next + P_next.T)
        return FilterCarry(m_next, P_next), (jnp.where(upd > 0, eps, 0.0), jnp.where(upd > 0, S, 1.0))

    # the first sample: a linear update of the initial state's position
    P0 = maps.P0.at[3, 3].set(s2)
    S0 = P0[0, 0] + R
    eps0 = data.y[0] - maps.m0[0]
    K0 = P0[:, 0] / S0 * data.update[0]
    IKH = jnp.eye(4) - jnp.outer(K0, jnp.eye(4)[0])
    m1, P1 = maps.m0 + K0 * eps0, IKH @ P0 @ IKH.T + R * jnp.outer(K0, K0)
    _, (eps, S) = jax.lax.scan(body, FilterCarry(m1, P1), (data.y[1:], data.u[:-1], data.u[1:], data.update[1:]))
    first = data.update[0] > 0
    return (jnp.concatenate([jnp.where(first, eps0, 0.0)[None], eps]),
            jnp.concatenate([jnp.where(first, S0, 1.0)[None], S]))


def neg_log_likelihood(spec: PemSpec, maps: PemMaps, theta: jax.Array, data: PemData) -> jax.Array:
    """V(θ) = ½ Σ_k (log S_k + ε_k²/S_k) over the used samples (the 2π constant dropped)."""
    eps, S = innovations(spec, maps, theta, data)
    return 0.5 * jnp.sum(data.update * (jnp.log(S) + eps**2 / S))


@functools.lru_cache(maxsize=8)
def _compiled(spec: PemSpec):
    """Jitted pieces for one problem structure: the NLL; NLL, gradient, Fisher information and
    per-sample scores from one forward-mode pass; the innovations."""

    def nll(theta, maps, data):
        return neg_log_likelihood(spec, maps, theta, data)

    def scoring(theta, maps, data):
        def f(th):
            out = innovations(spec, maps, th, data)
            return out, out

        (de, dS), (eps, S) = jax.jacfwd(f, has_aux=True)(theta)
        w = data.update
        # per-sample score dl_k/dθ of l_k = ½(log S_k + ε_k²/S_k)
        psi = w[:, None] * ((eps / S)[:, None] * de + (0.5 * (1.0 / S - eps**2 / S**2))[:, None] * dS)
        info = jnp.einsum("k,ki,kj->ij", w / S, de, de) + jnp.einsum("k,ki,kj->ij", 0.5 * w / S**2, dS, dS)
        value = 0.5 * jnp.sum(w * (jnp.log(S) + eps**2 / S))
        return value, jnp.sum(psi, axis=0), info, psi

    return jax.jit(nll), jax.jit(scoring), jax.jit(lambda theta, maps, data: innovations(spec, maps, theta, data))


class PemResult(NamedTuple):
    params: np.ndarray  # (5,) σ [N/m], F_C [N], m [kg], b [N s/m], u_0 [N]
    noise_std_N: float  # fitted s_n [N]
    theta: np.ndarray  # (6,) fitted coordinates
    nll: float
    iterations: int
    converged: bool
    seconds: float
    compile_seconds: float
    cov_theta: np.ndarray  # (6, 6) inverse observed information
    cov_theta_sandwich: np.ndarray | None  # (6, 6) H^-1 B H^-1, moves as clusters (None without blocks)
    ci95: dict  # name -> (lo, hi) natural units, from cov_theta
    ci95_sandwich: dict  # the same from the sandwich
    substeps: int
    samples: int
    checks: dict  # whiteness and cross-correlation tests (innovation_checks)
    information: str = "observed"  # what cov_theta inverts: "observed" (the Hessian) or "fisher" (where that was not positive definite)


def _ci(p: np.ndarray, s2: float, theta_cov: np.ndarray, du: np.ndarray) -> dict:
    z = 1.959963984540054
    # a variance that is not positive (an indefinite information) gives no interval, not a zero-width one
    var = np.diag(theta_cov) if np.all(np.isfinite(theta_cov)) else np.full(6, np.nan)
    se = np.sqrt(np.where(var > 0, var, np.nan))
    out = {}
    for i, name in enumerate(THETA_NAMES):
        if name in ("sigma", "f_c", "mass"):
            out[name] = (float(p[i] * math.exp(-z * se[i])), float(p[i] * math.exp(z * se[i])))
        elif name == "noise_var":
            out[name] = (float(s2 * math.exp(-z * se[i])), float(s2 * math.exp(z * se[i])))
        else:
            out[name] = (float(p[i] - z * se[i] * du[i]), float(p[i] + z * se[i] * du[i]))
    return out


def _inv(H: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(H) if np.all(np.isfinite(H)) else np.full_like(H, np.nan)
    except np.linalg.LinAlgError:
        return np.full_like(H, np.nan)


def make_problem(position: np.ndarray, force: np.ndarray, sample_rate_hz: float, quantum_m: float, p0: np.ndarray,
                 noise_std0: float, force_timing: str = "zoh", update: np.ndarray | None = None, friction: str | Any = "dahl",
                 substeps: int | None = None, m0: np.ndarray | None = None, P0: np.ndarray | None = None,
                 pad_to_bucket: bool = True) -> tuple[PemSpec, PemMaps, PemData]:
    """The scaled problem of one log: ``position`` [m], ``force`` (logged) [N] at ``sample_rate_hz``,
    encoder count ``quantum_m``; start ``p0`` (σ, F_C, m, b, u_0) and noise ``noise_std0`` [N].
    ``friction``: a name of ``niasa_jax.models.friction.MODELS`` or a model object (its state one
    ``force``).  The initial state: at the first sample, at rest, the friction force unknown within
    ±F_C (``m0``, ``P0`` override it)."""
    from .simfit import _substeps

    model = FRICTION_MODELS[friction] if isinstance(friction, str) else friction
    p0 = np.asarray(p0, np.float64).copy()
    if not math.isfinite(p0[3]):
        p0[3] = 0.0
    fs, q = float(sample_rate_hz), float(quantum_m) if quantum_m > 0 else 1e-9
    S_sub = int(substeps or (_substeps(p0, friction, fs) if isinstance(friction, str) else 16))
    y = (np.asarray(position, np.float64) - float(position[0])) / q
    v = np.diff(np.asarray(position, np.float64)) * fs
    vrms = float(np.sqrt(np.mean(v**2))) if v.size else 0.0
    vrms = vrms if vrms > 0 else q * fs
    du = np.array([0.0, 0.0, 0.0, abs(p0[1]) / vrms or 1.0, abs(p0[1]) or 1.0, 0.0])
    s2_0 = max(float(noise_std0), 1e-4 * abs(p0[1]), 1e-12) ** 2
    if m0 is None:
        m0 = np.zeros(4)
    if P0 is None:
        P0 = np.diag([QUANTISATION_VAR, 1.0, p0[1] ** 2 / 3.0, 0.0])
    maps = PemMaps(*(jnp.asarray(a, jnp.float64) for a in (p0, s2_0, du, q, 1.0 / fs, m0, P0)))
    upd = np.ones(y.size) if update is None else np.asarray(update, np.float64)
    f = np.asarray(force, np.float64)
    pad = (-y.size) % PAD_TO if pad_to_bucket else 0  # one compiled scan for logs of similar lengths
    if pad:  # padded samples are predicted only (update 0), the force held: they add nothing to V
        y, f, upd = np.pad(y, (0, pad), mode="edge"), np.pad(f, (0, pad), mode="edge"), np.pad(upd, (0, pad))
    data = PemData(jnp.asarray(y), jnp.asarray(f), jnp.asarray(upd))
    return PemSpec(model, S_sub, force_timing == "sampled"), maps, data


def fit_pem(spec: PemSpec, maps: PemMaps, data: PemData, blocks: np.ndarray | None = None, max_iter: int = 50,
            tol: float = 1e-5, verbose: bool = False, checks: bool = True) -> PemResult:
    """Maximum-likelihood fit of θ from the start in ``maps`` by damped Fisher scoring; stops when the
    NLL falls by less than ``tol`` (absolute: a log-likelihood change far below any test's
    resolution) or no damped step lowers it.  ``blocks`` (int per sample, the move; < 0 none):
    the sandwich's clusters."""
    t0 = time.perf_counter()
    nll_fn, scoring_fn, innov_fn = _compiled(spec)
    theta = jnp.zeros(6)
    value, grad, info, psi = scoring_fn(theta, maps, data)
    value = float(value)
    compile_s = time.perf_counter() - t0
    lam, it, converged = 1e-3, 0, False
    for it in range(1, max_iter + 1):
        g, F = np.asarray(grad), np.asarray(info)
        d = np.sqrt(np.maximum(np.diag(F), 1e-300))
        accepted = False
        while lam < 1e10:
            Fs = F / np.outer(d, d) + lam * np.eye(6)
            step = -np.linalg.solve(Fs, g / d) / d
            new = float(nll_fn(theta + jnp.asarray(step), maps, data))
            if math.isfinite(new) and new < value:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            converged = True  # no damped step lowers the NLL: at its minimum to rounding
            break
        fall = value - new
        theta = theta + jnp.asarray(step)
        lam = max(lam / 10.0, 1e-9)
        value, grad, info, psi = scoring_fn(theta, maps, data)
        value = float(value)
        if verbose:
            p, s2 = natural(maps, theta)
            print(f"  pem {it}: nll {value:.6f} (fell {fall:.3g}), sigma {float(p[0]):.5g}, f_c {float(p[1]):.5g}, "
                  f"m {float(p[2]):.5g}, s_n {math.sqrt(float(s2)):.3g}, lambda {lam:.1e}")
        if fall < tol:
            converged = True
            break
    H, information = observed_information(scoring_fn, theta, maps, data, np.asarray(info))
    cov = _inv(H)
    psi = np.asarray(psi)
    cov_sw = None
    if blocks is not None:
        b = np.full(psi.shape[0], -1, np.int64)
        b[: len(blocks)] = np.asarray(blocks)[: psi.shape[0]]
        ids = np.unique(b[b >= 0])
        if ids.size >= 2:
            G = np.stack([psi[b == c].sum(axis=0) for c in ids])
            B = G.T @ G * ids.size / (ids.size - 1)
            cov_sw = cov @ B @ cov
    p, s2 = (np.asarray(a) for a in natural(maps, theta))
    du = np.asarray(maps.du)
    eps, S = (np.asarray(a) for a in innov_fn(theta, maps, data))
    chk = innovation_checks(eps, S, np.asarray(data.update), np.asarray(data.y)) if checks else {}
    return PemResult(params=p, noise_std_N=float(math.sqrt(float(s2))), theta=np.asarray(theta), nll=value, iterations=it,
                     converged=converged, seconds=time.perf_counter() - t0, compile_seconds=compile_s, cov_theta=cov,
                     cov_theta_sandwich=cov_sw, ci95=_ci(p, float(s2), cov, du),
                     ci95_sandwich=_ci(p, float(s2), cov_sw, du) if cov_sw is not None else {},
                     substeps=int(spec.substeps), samples=int(np.sum(np.asarray(data.update) > 0)), checks=chk,
                     information=information)


#: step of the observed information's central differences of the exact gradient, in θ
HESSIAN_STEP = 1e-4


def observed_information(scoring_fn, theta: jax.Array, maps: PemMaps, data: PemData, fisher: np.ndarray) -> tuple[np.ndarray, str]:
    """The Hessian of V at θ by central differences of its exact (forward-mode) gradient, symmetrised
    (12 gradient passes: cheaper than compiling reverse mode through the scan), and which it is.  Its
    diagonal spans ten decades (σ's coordinate against the noise variance's), so differencing errors
    can leave the scaled matrix indefinite (measured with forward differences: a zero-width σ
    interval); then the Fisher information ``fisher`` (positive semi-definite by construction) is
    used instead: returns (matrix, "observed" or "fisher")."""
    H = np.zeros((6, 6))
    for j in range(6):
        e = jnp.zeros(6).at[j].set(HESSIAN_STEP)
        H[:, j] = (np.asarray(scoring_fn(theta + e, maps, data)[1]) - np.asarray(scoring_fn(theta - e, maps, data)[1])) / (2.0 * HESSIAN_STEP)
    H = 0.5 * (H + H.T)
    d = np.sqrt(np.abs(np.diag(H)))
    if np.all(np.isfinite(H)) and np.all(d > 0) and np.linalg.eigvalsh(H / np.outer(d, d))[0] > 1e-10:
        return H, "observed"
    return fisher, "fisher"


def ljung_box(e: np.ndarray, lags: int) -> tuple[float, float]:
    r"""Ljung–Box $Q = n(n+2)\sum_{l=1}^{L}\hat\rho_l^2/(n-l)$ of ``e`` and its χ²(L) tail."""
    from .simfit import chi2_tail

    e = np.asarray(e, np.float64) - np.mean(e)
    n = e.size
    c0 = float(e @ e)
    if n <= lags + 1 or c0 <= 0:
        return math.nan, math.nan
    rho = np.array([float(e[lag:] @ e[:-lag]) / c0 for lag in range(1, lags + 1)])
    Q = float(n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, lags + 1))))
    return Q, chi2_tail(Q, lags)


def displacement_since_reversal(y: np.ndarray, hysteresis: float = 1.0) -> np.ndarray:
    """Displacement [counts] of ``y`` since its last reversal, a reversal being a move of more than
    ``hysteresis`` counts back from the extreme reached since the one before (a play operator, so
    that a count's dither is no reversal)."""
    out = np.zeros(y.size)
    start, ext, direction = float(y[0]), float(y[0]), 1.0  # the first move taken as rising until y falls back
    for k in range(y.size):
        yk = float(y[k])
        if direction * (yk - ext) > 0:
            ext = yk
        elif direction * (ext - yk) > hysteresis:
            direction, start, ext = -direction, ext, yk
        out[k] = yk - start
    return out


def cross_test(e: np.ndarray, z: np.ndarray, lags: int) -> tuple[float, float]:
    r"""ζ of the innovations ``e`` regressed on ``z`` at lags 1 … ``lags`` (z_{k-1} … z_{k-L}):
    $\zeta = \hat r^\top(\Phi^\top\Phi)^{+}\hat r/\hat\sigma_e^2$, $\hat r = \Phi^\top e$, and its
    χ²(rank Φ) tail.  Under the model e is independent of the past, so ζ ~ χ² (Ljung, ch. 16.6)."""
    from .simfit import chi2_tail

    n = e.size
    if n <= 2 * lags + 2:
        return math.nan, math.nan
    ee = e[lags:] - np.mean(e[lags:])
    Phi = np.stack([z[lags - lag:n - lag] for lag in range(1, lags + 1)], axis=1)
    Phi = Phi - Phi.mean(axis=0)
    scale = np.sqrt(np.sum(Phi**2, axis=0))
    if not np.any(scale > 0):
        return math.nan, math.nan
    Phi = Phi / np.where(scale > 0, scale, 1.0)
    U, sv, _ = np.linalg.svd(Phi, full_matrices=False)
    keep = sv > 1e-8 * sv[0]
    proj = U[:, keep].T @ ee
    zeta = float(proj @ proj) / float(np.mean(ee**2))
    return zeta, chi2_tail(zeta, int(keep.sum()))


#: size of each innovation test (whiteness, cross-correlation with the velocity, with the displacement since reversal)
CHECK_ALPHA = 0.01


def innovation_checks(eps: np.ndarray, S: np.ndarray, update: np.ndarray, y: np.ndarray) -> dict:
    """The normalised innovations' whiteness and cross-correlation tests (module docstring); the
    causal motion signals from the encoder alone: its last increment and the displacement since its
    last reversal, both at samples before k."""
    used = update > 0
    e = eps / np.sqrt(S)
    vel = np.concatenate([[0.0], np.diff(y)])
    disp = displacement_since_reversal(y)
    out: dict[str, Any] = {"alpha": CHECK_ALPHA, "normalised_innovation_rms": float(np.sqrt(np.mean(e[used] ** 2)))}
    Q, pq = ljung_box(e[used], WHITENESS_LAGS)
    out["whiteness"] = {"statistic": Q, "lags": WHITENESS_LAGS, "p_value": pq, "passed": bool(pq >= CHECK_ALPHA)}
    for name, z in (("velocity", vel), ("displacement_since_reversal", disp)):
        zeta, pz = cross_test(e[used], z[used], CROSS_LAGS)
        out[f"cross_{name}"] = {"statistic": zeta, "lags": CROSS_LAGS, "p_value": pz, "passed": bool(pz >= CHECK_ALPHA)}
    out["passed"] = bool(all(out[k]["passed"] for k in ("whiteness", "cross_velocity", "cross_displacement_since_reversal")))
    return out


#: the prediction-error fit's interval limits for σ and F_C (relative 95 % half-widths): issue 21's slow-log targets
TARGET_HALF_WIDTH = {"sigma": 0.03, "f_c": 0.01}
_JSON = {"sigma": "sigma", "f_c": "f_c", "mass": "mass", "viscous": "viscous", "offset": "force_offset"}
_UNITS = {"sigma": "N/m", "f_c": "N", "mass": "kg", "viscous": "N s/m", "offset": "N"}


def checks_reason(checks: dict) -> str:
    """One line: which innovation tests refused (module docstring)."""
    bad = [f"{k.replace('cross_', 'cross-correlation with the ').replace('_', ' ')} p {checks[k]['p_value']:.2g}"
           for k in ("whiteness", "cross_velocity", "cross_displacement_since_reversal") if not checks[k]["passed"]]
    return (f"model does not explain the log (prediction-error innovation tests at {100 * checks['alpha']:g} %: "
            + ", ".join(bad) + ")")


def verdict_of(failed: list[tuple[str, str]]) -> dict[str, Any]:
    """A parameter's verdict from the checks that refuse it, ``(check, reason)`` each: identified where
    none does; else every reason (``"prediction error: a; b"``) and every check
    (``prediction_error.CHECK``), so that a too-wide interval does not hide that the model does not
    explain the log."""
    if not failed:
        return {"identified": True}
    return {"identified": False, "reason": "prediction error: " + "; ".join(r for _, r in failed),
            "failed_checks": [f"prediction_error.{c}" for c, _ in failed]}


def fit_prepared(prep, start: np.ndarray, verbose: bool = False) -> dict:
    """The prediction-error fit of a prepared log (:class:`identification.inverse_dynamics.Prepared`)
    from ``start`` (σ, F_C, m, b, u_0), as a JSON block with its own verdict: σ and F_C identified
    only where the fit converged, every innovation test passed and their 95 % intervals lie within
    :data:`TARGET_HALF_WIDTH` (m: within ±50 %, as the simulation-error fit's)."""
    from .simfit import force_noise

    raw = prep.raw_force if prep.raw_force is not None else prep.traj.force
    noise = force_noise(raw, prep.traj.weight)["noise_std_N"]
    r = fit_pem(*make_problem(prep.position, raw, prep.sample_rate_hz, prep.quantum_m, start, noise, prep.force_timing),
                blocks=prep.blocks, verbose=verbose)
    why = None
    if not r.converged:
        why = ("not converged", f"the fit stopped at its {r.iterations} iterations without converging")
    elif not r.checks.get("passed"):
        why = ("innovations", checks_reason(r.checks))
    params: dict[str, dict] = {}
    for i, name in enumerate(THETA_NAMES[:5]):
        lo, hi = r.ci95[name]
        ok = math.isfinite(lo) and math.isfinite(hi)
        e: dict[str, Any] = {"value": float(r.params[i]), "unit": _UNITS[name], "ci95": [lo, hi] if ok else None,
                             "ci95_sandwich": list(r.ci95_sandwich[name]) if r.ci95_sandwich else None}
        failed: list[tuple[str, str]] = []  # (check, reason), every one that refuses the parameter
        if name in ("sigma", "f_c", "mass"):
            rel = 0.5 * math.log(hi / lo) if ok and lo > 0 and hi > 0 else math.inf
            limit = TARGET_HALF_WIDTH.get(name, 0.5)
            e["rel_half_width"] = rel
            if not rel <= limit:
                failed.append(("interval_width", f"95% interval too wide (relative half-width {rel:.3g} > {limit:g})"))
        elif not ok:
            failed.append(("interval_width", "no finite interval"))
        if name in ("sigma", "f_c") and why:
            failed.append(why)
        params[_JSON[name]] = e | verdict_of(failed)
    return {"parameters": params, "noise_std_N": r.noise_std_N, "noise_start_N": float(noise), "checks": r.checks,
            "start": {_JSON[n]: float(v) for n, v in zip(THETA_NAMES, start)},
            "fit": {"converged": r.converged, "iterations": r.iterations, "nll": r.nll, "seconds": r.seconds,
                    "compile_seconds": r.compile_seconds, "substeps": r.substeps, "samples": r.samples,
                    "information": r.information}}
