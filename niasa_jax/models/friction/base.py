"""The friction-model interface.

A friction model is a small frozen dataclass holding *static structure only* (no arrays).  Its
numbers live in a separate parameter pytree (a ``NamedTuple`` of arrays) so that changing a value
never recompiles.  Every model provides

- ``init(params, force0) -> state``: a state whose friction force is ``force0`` [N] (clipped to what
  the model can hold),
- ``update(params, state, dx, dt) -> state``: the state after the contact moved by ``dx`` [m] along a
  straight line in time ``dt`` [s].  Updates are *exact* for such an increment (closed form), never
  an explicit Euler step of the stiff friction ODE: one servo period covers many times the
  pre-rolling length ``F_C/σ``,
- ``force(params, state) -> F`` [N], the friction force opposing positive motion (``m ẍ = u − F``),
- ``stiffness(params, state, direction) -> dF/dx`` [N/m] for continued motion in ``direction``
  (±1): what NIASA's nominal model feeds into its integral gain (eq. 13),
- ``max_stiffness(params) -> k`` [N/m]: the largest tangent stiffness the model can show, used to
  check that the plant's substep resolves the pre-rolling resonance ``sqrt(k/m)``.

Everything is written for one trial (scalars); the batch engine vmaps.  A new model is one new file.
"""

from __future__ import annotations

from typing import Any, Protocol

Array = Any  # jax.Array or a Python/NumPy scalar


class FrictionModel(Protocol):
    name: str

    def init(self, params: Any, force0: Array) -> Any: ...

    def update(self, params: Any, state: Any, dx: Array, dt: Array) -> Any: ...

    def force(self, params: Any, state: Any) -> Array: ...

    def stiffness(self, params: Any, state: Any, direction: Array) -> Array: ...

    def max_stiffness(self, params: Any) -> Array: ...
