"""`niasa robustness --structure` (issue 23): the first-mode map's cells are Monte Carlo runs of the
study with that mode, and its options fail in one line."""

from __future__ import annotations

import numpy as np
import pytest

from niasa_jax.cli import main as cli_main
from niasa_jax.config.study import Study
from niasa_jax.errors import NiasaError
from niasa_jax.studies import structure_map as SM


@pytest.mark.parametrize("argv, says", [
    (["--truths", "none"], "--truths none leaves nothing to run"),
    (["--truths", "dahl", "--mode-hz", "300"], "add --structure"),
])
def test_structure_options_fail_in_one_line(tmp_path, capsys, argv, says):
    assert cli_main(["robustness", "--out", str(tmp_path / "r"), *argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err


def test_mode_study_adds_the_default_mode_and_refuses_two_mass():
    s = SM.mode_study(Study())
    assert s.structure.mode_motor_participation == (0.5,) and s.structure.mode_encoder_participation == (-0.5,)
    mine = Study(structure={"mode_frequency_hz": [900.0], "mode_damping": [0.02], "mode_motor_participation": [0.3],
                            "mode_encoder_participation": [0.3]})
    assert SM.mode_study(mine) is mine
    with pytest.raises(NiasaError, match="structure.two_mass"):
        SM.mode_study(Study(structure={"two_mass": True}))
    with pytest.raises(NiasaError, match="--mode-hz"):
        SM.structure_map(Study(), frequencies_hz=[-1.0])


@pytest.mark.slow
def test_a_map_cell_is_the_montecarlo_of_the_study_with_that_mode():
    """Each cell's statistics equal those of ``niasa_jax.montecarlo`` on the study whose first mode is
    the cell's, the same seed and trials (the grid plumbing), and the 300 Hz / 0.5 % cell is unstable
    for both controllers where the 2 kHz one is not (the unstable fraction sees a ringing loop)."""
    import niasa_jax as nj

    study = Study(sim={"record_s": 0.4, "tolerances_nm": [10, 100]})
    doc = SM.structure_map(study, trials=6, seed=4, frequencies_hz=[300.0, 2000.0], dampings=[0.005], with_margins=False)
    for i, f in enumerate((300.0, 2000.0)):
        s = study.replace(structure={"mode_frequency_hz": [f], "mode_damping": [0.005], **SM.DEFAULT_MODE})
        mc = nj.montecarlo(s, trials=6, seed=4, controllers="both", progress=False)
        for c in ("pid", "niasa"):
            for tol in ("10", "100"):
                ref = mc.summary[c][tol]
                assert doc[c][tol]["mean_ms"][i][0] == ref["mean_ms"]
                assert doc[c][tol]["unsettled_fraction"][i][0] == pytest.approx(1.0 - ref["settled_fraction"], abs=1e-15)
            st = np.asarray(mc.settle_time_s[c])[:, 1]
            assert doc[c]["10"]["unstable_fraction"][i][0] == pytest.approx(np.mean(~np.isfinite(st)), abs=1e-15)
    for c in ("pid", "niasa"):
        assert doc[c]["10"]["unstable_fraction"][0][0] == 1.0 and doc[c]["10"]["unstable_fraction"][1][0] == 0.0
