"""Figures (host-side matplotlib): settling distributions and traces (:mod:`.settling`), the paper's
Section V figures (:mod:`.error_dynamics`) and Section VI figures (:mod:`.experiment`), robustness
maps."""
