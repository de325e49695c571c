"""niasa_jax.studies.margins against the loop built here from the equations.

References: the rigid mass's ZOH response in closed form, P(e^{jθ}) = −T_s² cos(θ/2) e^{−jθ/2}/(4 m sin²(θ/2)),
with the crossovers found by scipy's brentq; scipy.signal.freqz of the loop's polynomials (the plant
from scipy's cont2discrete + ss2tf of matrices written from the equations in tests/test_structure.py,
the PID from eqs. 7–12); closed-loop roots of the characteristic polynomial by numpy.roots.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.signal import cont2discrete, freqz, tf2ss

from niasa_jax.config.schema import auto_ki
from niasa_jax.models import structure as S
from niasa_jax.studies import margins as G
from test_structure import reference_matrices

TS = 1.0 / 8000.0
M, KP, KD = 1.8, 8e5, 850.0
KI = auto_ki(KP, KD, M)


def pid_polys(kp, ki, kd, ts, delay=False, filt_hz=None):
    """C(z) z^{-d} as (b, a) in powers of z^{-1}, from u_k = k_P e_k + D_k + I_k (eqs. 7–12)."""
    a_f = 0.0 if filt_hz is None else math.exp(-2 * math.pi * filt_hz * ts)
    # D(z) = kd/ts (1 − z^-1)(1 − a_f)/(1 − a_f z^-1), I(z) = ts ki /(1 − z^-1); common denominator
    # (1 − z^-1)(1 − a_f z^-1).
    den = np.polymul([1.0, -1.0], [1.0, -a_f])
    num = kp * den + (kd / ts) * (1 - a_f) * np.polymul([1.0, -1.0], [1.0, -1.0]) + ts * ki * np.array([1.0, -a_f, 0.0])
    if delay:
        num = np.concatenate([[0.0], num])
        den = np.concatenate([den, [0.0]])
    return num, den


def rigid_closed_form(theta):
    return -TS ** 2 * np.cos(theta / 2) * np.exp(-0.5j * theta) / (4 * M * np.sin(theta / 2) ** 2)


def loop_closed_form(f, kp=KP, ki=KI, kd=KD, delay=False):
    theta = 2 * np.pi * f * TS
    zi = np.exp(-1j * theta)
    c = kp + kd / TS * (1 - zi) + TS * ki / (1 - zi)
    return c * rigid_closed_form(theta) * (zi if delay else 1.0)


def closed_loop_roots(plant_num, plant_den, kp, ki, kd, delay=False, filt_hz=None):
    """Roots in z of den_P den_C + num_P num_C (all polynomials in z, descending)."""
    b, a = pid_polys(kp, ki, kd, TS, delay, filt_hz)  # in z^-1: multiply by z^len-1 -> same coefficients in z
    return np.roots(np.polyadd(np.polymul(plant_den, a), np.polymul(plant_num, b)))


RIGID = (S.StructureConfig(), S.structure_params(M))


@pytest.mark.parametrize("delay", [False, True])
def test_rigid_pid_against_the_closed_form(delay):
    loop = G.PIDLoop(KP, KI, KD, TS, delay)
    m = G.loop_margins(*RIGID, loop)
    ref = loop_closed_form(m.frequency_hz, delay=delay)
    assert np.abs(m.response / ref - 1).max() <= 1e-9
    # crossovers of the closed form by brentq on brackets of a grid of our own
    f = np.geomspace(1.0, 3999.0, 997)
    lf = loop_closed_form(f, delay=delay)
    mag = lambda x: abs(loop_closed_form(x, delay=delay)) - 1  # noqa: E731
    im = lambda x: loop_closed_form(x, delay=delay).imag  # noqa: E731
    gc = [brentq(mag, f[i], f[i + 1], xtol=1e-13, rtol=1e-14) for i in np.nonzero(np.diff(np.sign(np.abs(lf) - 1)))[0]]
    pc = [brentq(im, f[i], f[i + 1], xtol=1e-13, rtol=1e-14) for i in np.nonzero(np.diff(np.sign(lf.imag)))[0]
          if lf.real[i] < 0 and lf.real[i + 1] < 0]
    assert len(gc) == 1 and len(pc) == 2  # conditionally stable: one phase crossover below, one above the crossover
    pm = 180 + np.degrees(np.angle(loop_closed_form(gc[0], delay=delay)))
    gms = [-20 * np.log10(abs(loop_closed_form(x, delay=delay))) for x in pc]
    assert m.phase_margin_hz == pytest.approx(gc[0], rel=1e-9)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-7)
    assert m.gain_margin_hz == pytest.approx(pc[1], rel=1e-9)
    assert m.gain_margin_db == pytest.approx(gms[1], abs=1e-7)
    assert m.lower_gain_margin_hz == pytest.approx(pc[0], rel=1e-9)
    assert m.lower_gain_margin_db == pytest.approx(gms[0], abs=1e-7)
    # the rigid mass with the factory PID (docs/tune.md quotes these): PM 30.8° at 118.5 Hz, GM 29.6 dB
    # at 1924 Hz, lower GM −15.5 dB at 43.7 Hz; with the delay PM 25.5°, GM 21.4 dB at 904 Hz, −14.3 dB
    pm_ref, gm_ref, lgm_ref, gm_hz = (25.48, 21.40, -14.32, 904.3) if delay else (30.82, 29.57, -15.48, 1924.3)
    assert (round(m.phase_margin_deg, 2), round(m.gain_margin_db, 2), round(m.lower_gain_margin_db, 2)) == (pm_ref, gm_ref, lgm_ref)
    assert round(m.gain_margin_hz, 1) == gm_hz and round(m.phase_margin_hz, 1) == 118.5
    assert m.stable and (G.refusal(m) is None) == (not delay)


STRUCT = (S.StructureConfig(modes=1, current_loop=1),
          S.structure_params(M, 1.0, mode_frequency=[900.0], mode_damping=[0.02], mode_encoder=[-0.3],
                             mode_motor=[0.6], current_bandwidth=3000.0))


def structured_plant():
    a, b, c = reference_matrices("modal", b=1.0, modes=[(900.0, 0.02, -0.3, 0.6)], loop=1, f_c=3000.0)
    ad, bd, cd, _, _ = cont2discrete((a, b[:, :1], c[:1], np.zeros((1, 1))), TS, method="zoh")
    return ad, bd, cd


def feedback_eigenvalues(plant, gain=1.0, **pid):
    """Eigenvalues of the plant in negative feedback with the PID as a state space (scipy tf2ss)."""
    ad, bd, cd = plant
    ac, bc, cc, dc = tf2ss(*pid_polys(KP, KI, KD, TS, **pid))
    cc, dc = gain * cc, gain * dc
    top = np.hstack([ad - bd @ dc @ cd, bd @ cc])
    bottom = np.hstack([-bc @ cd, ac])
    return np.linalg.eigvals(np.vstack([top, bottom]))


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")  # tf2ss strips the delay's leading zero
def test_structured_loop_against_scipy():
    """Rigid mass + anti-phase 900 Hz mode + 3 kHz current loop, delay and a 2 kHz derivative filter."""
    pid = dict(delay=True, filt_hz=2000.0)
    loop = G.PIDLoop(KP, KI, KD, TS, True, 2000.0)
    m = G.loop_margins(*STRUCT, loop, points=1500)
    ad, bd, cd = structured_plant()
    z = np.exp(2j * np.pi * m.frequency_hz * TS)
    hp = np.array([(cd @ np.linalg.solve(zk * np.eye(len(ad)) - ad, bd))[0, 0] for zk in z])
    _, hc = freqz(*pid_polys(KP, KI, KD, TS, **pid), worN=2 * np.pi * m.frequency_hz * TS)
    assert np.abs(m.response / (hp * hc) - 1).max() <= 1e-9
    eig = feedback_eigenvalues((ad, bd, cd), **pid)
    assert m.stable and m.spectral_radius == pytest.approx(np.abs(eig).max(), abs=1e-9)
    # scaling the loop gain by the gain margin puts a closed-loop pole on the unit circle at the
    # phase-crossover frequency (upper and lower margin)
    for db, hz in ((m.gain_margin_db, m.gain_margin_hz), (m.lower_gain_margin_db, m.lower_gain_margin_hz)):
        r = feedback_eigenvalues((ad, bd, cd), 10 ** (db / 20), **pid)
        theta = 2 * np.pi * hz * TS
        j = np.argmin(np.abs(r - np.exp(1j * theta)))
        assert abs(r[j] - np.exp(1j * theta)) <= 1e-6


def test_niasa_gain_and_refusal():
    """NIASA's integral gain near a reversal, (σ̂ + k_P)/τ_d = 4.8e8 N/(m s): the rigid mass without
    a friction spring is closed-loop unstable (roots), the pre-sliding spring of 8 N/µm restores it."""
    assert G.niasa_integral_gain(KP, 0.01, 4e6) == pytest.approx(4.8e8, rel=1e-15)
    m = G.niasa_margins(*RIGID, kp=KP, kd=KD, tau_d=0.01, sigma_hat=4e6, servo_period=TS)
    num = np.array([1.0, 1.0]) * TS ** 2 / (2 * M)
    den = np.array([1.0, -2.0, 1.0])
    r = closed_loop_roots(num, den, KP, 4.8e8, KD)
    assert not m.stable and m.spectral_radius == pytest.approx(np.abs(r).max(), abs=1e-9)
    assert G.refusal(m).startswith("closed loop unstable")
    # a friction spring k_f to ground: P(s) = 1/(m s² + k_f), ZOH closed form
    kf = 8e6
    mk = G.niasa_margins(*RIGID, kp=KP, kd=KD, tau_d=0.01, sigma_hat=4e6, servo_period=TS, friction_stiffness=kf)
    w0 = math.sqrt(kf / M)
    c = math.cos(w0 * TS)
    num_k = (1 - c) / kf * np.array([1.0, 1.0])  # ZOH of 1/(m s² + k): (1 − cos ω0T)/k (z + 1)/(z² − 2cz + 1)
    r = closed_loop_roots(num_k, np.array([1.0, -2 * c, 1.0]), KP, 4.8e8, KD)
    assert mk.stable and mk.spectral_radius == pytest.approx(np.abs(r).max(), abs=1e-9)
    ok = G.loop_margins(*RIGID, G.PIDLoop(KP, KI, KD, TS))
    assert G.refusal(ok) is None
    assert "phase margin" in G.refusal(G.loop_margins(*RIGID, G.PIDLoop(KP, KI, KD, TS, True)))


def notch_lowpass_polys(f_n=1500.0, zz=0.1, zp=0.7, f_lp=2000.0):
    """A prewarped bilinear notch and a first-order low-pass as (b, a) in z^{-1}, from their equations."""
    w = 2 * np.pi * f_n
    k = w / np.tan(w * TS / 2)
    a0 = k * k + 2 * zp * w * k + w * w
    nb = np.array([k * k + 2 * zz * w * k + w * w, 2 * (w * w - k * k), k * k - 2 * zz * w * k + w * w]) / a0
    na = np.array([a0, 2 * (w * w - k * k), k * k - 2 * zp * w * k + w * w]) / a0
    al = 1 - math.exp(-2 * math.pi * f_lp * TS)  # y_k = y_{k-1} + α(u_k − y_{k-1})
    return (nb, na), (np.array([al]), np.array([1.0, al - 1.0]))


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_output_filter_against_scipy():
    """A notch and a low-pass on the controller output (the tuning benchmark's loop shaping), with the
    delay, on the structured plant: response against freqz of the product of the polynomials,
    stability against the eigenvalues of the scipy state-space loop, and the gain margin puts a
    closed-loop pole on the unit circle."""
    notch, lp = notch_lowpass_polys()
    loop = G.PIDLoop(KP, KI, KD, TS, True, shaping=G.cascade(notch, lp))
    m = G.loop_margins(*STRUCT, loop, points=1500)
    ad, bd, cd = structured_plant()
    z = np.exp(2j * np.pi * m.frequency_hz * TS)
    hp = np.array([(cd @ np.linalg.solve(zk * np.eye(len(ad)) - ad, bd))[0, 0] for zk in z])
    pb, pa = pid_polys(KP, KI, KD, TS, delay=True)
    cb = np.convolve(np.convolve(pb, notch[0]), lp[0])  # (np.polymul would drop the delay's leading zero)
    ca = np.convolve(np.convolve(pa, notch[1]), lp[1])
    _, hc = freqz(cb, ca, worN=2 * np.pi * m.frequency_hz * TS)
    assert np.abs(m.response / (hp * hc) - 1).max() <= 1e-9

    def eig(gain):
        # tf2ss reads descending powers of z, right-aligned: pad b (in z^-1) to a's length at the end
        ac, bc, cc, dc = tf2ss(np.pad(cb, (0, len(ca) - len(cb))), ca)
        cc, dc = gain * cc, gain * dc
        return np.linalg.eigvals(np.vstack([np.hstack([ad - bd @ dc @ cd, bd @ cc]), np.hstack([-bc @ cd, ac])]))

    assert m.spectral_radius == pytest.approx(np.abs(eig(1.0)).max(), abs=1e-9)
    r = eig(10 ** (m.gain_margin_db / 20))
    assert np.abs(r - np.exp(2j * np.pi * m.gain_margin_hz * TS)).min() <= 1e-6
    # the low-pass's lag costs phase margin against the same loop without it
    plain = G.loop_margins(*STRUCT, G.PIDLoop(KP, KI, KD, TS, True, shaping=notch), points=1500)
    assert m.phase_margin_deg < plain.phase_margin_deg


def test_phase_margin_is_the_distance_to_minus_180_at_every_crossover():
    """NIASA's gain near a reversal on the rigid mass with a friction spring: several gain
    crossovers, one with ∠L above 0 (the spring's resonance); the margin is the smallest |180° + ∠L|
    (wrapped) over the crossovers of the closed form, found by brentq."""
    kf, ki = 4e6, G.niasa_integral_gain(KP, 0.01, 4e6)
    m = G.niasa_margins(*RIGID, kp=KP, kd=KD, tau_d=0.01, sigma_hat=4e6, servo_period=TS, friction_stiffness=kf)
    w0 = math.sqrt(kf / M)

    def lf(f):
        theta = 2 * np.pi * f * TS
        zi = np.exp(-1j * theta)
        c = KP + KD / TS * (1 - zi) + TS * ki / (1 - zi)
        cw = math.cos(w0 * TS) if np.isscalar(f) else np.cos(w0 * TS)
        p = (1 - cw) / kf * (zi + zi * zi) / (1 - 2 * cw * zi + zi * zi)  # ZOH of 1/(m s² + k_f)
        return c * p

    f = np.geomspace(1.0, 3995.0, 4001)
    g = np.abs(lf(f)) - 1
    gc = [brentq(lambda x: abs(lf(x)) - 1, f[i], f[i + 1], xtol=1e-12) for i in np.nonzero(np.diff(np.sign(g)))[0]]
    assert len(gc) >= 2
    pms = [abs((180 + np.degrees(np.angle(lf(x))) + 180) % 360 - 180) for x in gc]
    assert m.stable and m.phase_margin_deg == pytest.approx(min(pms), abs=1e-6)
    assert m.phase_margin_deg > 30 and G.refusal(m) is None  # 147.6°: the loop passes
