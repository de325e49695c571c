r"""Maxwell-slip friction written from its definition, for tests; imports nothing from ``niasa_jax``.

Generalized Maxwell-slip (Lampaert, Al-Bender, Swevers 2003; without the Stribeck curve):
N elementary elasto-slide elements in parallel, element j a spring of stiffness $k_j$ [N/m] whose
force $z_j$ sticks while $|z_j| < f_j$ and slides at $\pm f_j$ [N] (its break-away force).  For
any monotone increment $\Delta x$ the exact update is $z_j \leftarrow \operatorname{clip}(z_j +
k_j\Delta x, -f_j, f_j)$, and the friction force is $F = \sum_j z_j$.  Starting from rest
($z = 0$), the virgin curve is $F(x) = \sum_j \min(k_j x, f_j)$, of initial slope $\sum_j k_j$ and
sliding level $\sum_j f_j$.

:func:`layout_like_dahl` is the element layout the package's docstring claims for
``maxwell_slip_like_dahl`` (niasa_jax/friction/maxwell_slip.py), written here from that text, not
from its code: break displacements $d_j = 4 (j/N) F_C/\sigma$, $j = 1..N$; $k_j$ the drop of
Dahl's tangent stiffness $\sigma e^{-\sigma x/F_C}$ across element j's interval, the intervals
having their edges half-way between neighbouring $d_j$ (first edge 0, last ∞), so $\sum k_j =
\sigma$; $f_j = k_j d_j$ rescaled so that $\sum f_j = F_C$.
"""

from __future__ import annotations

import math


def layout_like_dahl(sigma: float, f_c: float, n: int) -> tuple[list[float], list[float]]:
    """Element stiffnesses [N/m] and break forces [N] (see the module docstring)."""
    d = [4.0 * (j / n) * f_c / sigma for j in range(1, n + 1)]
    edges = [0.0] + [0.5 * (d[j] + d[j + 1]) for j in range(n - 1)] + [math.inf]
    tangent = [sigma * math.exp(-sigma * e / f_c) for e in edges]  # σ e^{−σx/F_C}; 0 at x = ∞
    k = [tangent[j] - tangent[j + 1] for j in range(n)]
    f = [kj * dj for kj, dj in zip(k, d)]
    total = sum(f)
    return k, [fj * f_c / total for fj in f]


def force_sequence(dx, stiffness, break_force, z0=None) -> list[float]:
    """Friction force [N] after each increment of ``dx`` [m], from the element forces ``z0`` (rest)."""
    z = [0.0] * len(stiffness) if z0 is None else list(z0)
    out = []
    for d in dx:
        z = [min(max(zj + kj * d, -fj), fj) for zj, kj, fj in zip(z, stiffness, break_force)]
        out.append(sum(z))
    return out
