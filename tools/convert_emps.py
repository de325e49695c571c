"""Convert the EMPS benchmark's estimation set (CSV) into ``data/emps.mcap`` in the stage convention.

    .venv/bin/python tools/convert_emps.py [--csv ../shared/data/emps/EMPS_train.csv] [--out data/emps.mcap]

A use of the generic converter (``identification.convert``; the same as ``niasa convert
EMPS_train.csv --position qm --force vir --force-scale 35.15065 --command qg --time-column t
--rate-hz 1000 --encoder-resolution auto``), with EMPS's own ``stage`` record. Signals: position =
``qm`` [m], force = ``gtau * vir`` [N] with gtau = 35.15065 N/V, command = ``qg`` [m], on the nominal
1 kHz grid (the CSV's time column deviates from ``i * 1 ms`` only by float noise; the largest
deviation is recorded in the metadata). A metadata record ``"stage"`` carries the
provenance, units and the published identification values (``../shared/data/emps/README.md``).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from identification.convert import encoder_step, read_table, stage_record, to_signals  # noqa: E402
from identification.mcap import load_log, write_log  # noqa: E402
from niasa_jax.errors import NiasaError  # noqa: E402

GTAU_N_PER_V = 35.15065
RATE_HZ = 1000.0
# the CSV's time column may deviate from the nominal grid by float noise only (it does by 32 ns)
MAX_GRID_DEVIATION_S = 1e-6

def _default_csv() -> str:
    """``shared/data/emps/EMPS_train.csv`` beside the repository (or beside a folder above it: a worktree)."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for _ in range(4):
        here = os.path.dirname(here)
        cand = os.path.join(here, "shared", "data", "emps", "EMPS_train.csv")
        if os.path.isfile(cand):
            return cand
    return os.path.join("..", "shared", "data", "emps", "EMPS_train.csv")


DEFAULT_CSV = _default_csv()


def convert(csv_path: str, out_path: str) -> dict[str, str]:
    """Write the MCAP log; return the ``"stage"`` metadata record written.

    The generic converter (``identification.convert``, ``niasa convert``) reads the columns, scales
    vir by gtau and snaps the time column to the 1 kHz grid; this script adds EMPS's provenance and
    published values as the ``stage`` record.
    """
    table = read_table(csv_path)
    if table.names != ["t", "qm", "qg", "vir"]:
        raise SystemExit(f"{csv_path}: expected columns t,qm,qg,vir (found {','.join(table.names)})")
    sig = to_signals(table, position="qm", force="vir", force_scale=GTAU_N_PER_V, command="qg", time_column="t", rate_hz=RATE_HZ)
    dev = sig.grid_deviation_s
    if dev > MAX_GRID_DEVIATION_S:
        raise SystemExit(f"{csv_path}: time column is not a 1 kHz grid (deviation {dev:g} s)")
    quantum = encoder_step(sig.position)  # smallest step: one count
    stage = stage_record({
        "name": "EMPS",
        "description": "Electro-Mechanical Positioning System: prismatic axis, DC motor and screw, measured in closed loop",
        "source": "Janot, Gautier, Brunot, 'Data Set and Reference Models of EMPS', Nonlinear System Identification Benchmarks 2019 (nonlinearbenchmark.org); estimation set EMPS_train.csv",
        "source_sha256": table.sha256,
        "units": "position qm [m], force gtau*vir [N], command qg [m], time [s]",
        "position": "qm, motor-side encoder position in load units",
        "force": f"gtau * vir with gtau = {GTAU_N_PER_V} N/V (vir is the drive voltage)",
        "command": "qg, reference position of the position loop",
        "gtau_N_per_V": repr(GTAU_N_PER_V),
        "vir_saturation": "vir saturates at +-10 V (force +-351.5 N); in this set |vir| <= 4.33 V",
        "servo_rate_hz": repr(RATE_HZ),
        "encoder_resolution_m": f"{quantum:.6g}",
        "moving_mass_kg": "95.1089",
        "published_M_kg": "95.1089",
        "published_Fv_Ns_per_m": "203.5034",
        "published_Fc_N": "20.3935",
        "published_offset_N": "-3.1648",
        "published_relative_force_error": "0.0408",
        "published_model": "gtau*vir = M*qdd + Fv*qd + Fc*sign(qd) + offset (inverse dynamic model, least squares)",
        "position_loop": "nu = kp*kv*(qg - qm) - kv*qd, kp = 160.18 1/s, kv = 243.45 V/(m/s)",
        "time_note": f"time is the nominal i*1 ms grid; the CSV time column deviates by at most {dev:.3g} s",
    }, servo_rate_hz=sig.rate_hz)
    write_log(out_path, sig.t, sig.position, sig.force, sig.command, metadata={"stage": stage})
    log = load_log(out_path)
    assert np.array_equal(log.position, sig.position) and np.array_equal(log.force, sig.force) and np.array_equal(log.command, sig.command)
    return stage


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default=DEFAULT_CSV)
    ap.add_argument("--out", default=os.path.join("data", "emps.mcap"))
    args = ap.parse_args(argv)
    try:
        stage = convert(args.csv, args.out)
    except NiasaError as exc:
        print(f"convert_emps: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes) from {args.csv} (sha256 {stage['source_sha256']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
