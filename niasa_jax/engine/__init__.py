"""The batch simulator: one trial's ``lax.scan`` (:mod:`.simulate`) and its settling metrics, trial
sampling and the sharded chunks (:mod:`.batch`), the study runner (:mod:`.runner`), fleet chunking,
checkpoints and processes, statistics, and the compiled-program cache."""
