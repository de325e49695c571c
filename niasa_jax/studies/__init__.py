"""Studies built on the engine: the paper's error dynamics (Section V, :mod:`.error_dynamics`) and
simulated experiment (Section VI, :mod:`.experiment`), robustness maps, controller tuning, and
simulated stage logs (:mod:`.logsim`)."""
