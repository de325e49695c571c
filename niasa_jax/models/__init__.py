"""One trial's physics, written for one trial (the engine vmaps): friction models (``friction/``,
one per file behind :class:`~niasa_jax.models.friction.base.FrictionModel`), controllers
(``control/``: PID, NIASA), move profiles and servo-loop effects."""
