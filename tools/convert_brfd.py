"""Convert a test of the banded rotary friction device (BRFD) dataset into a stage log.

    .venv/bin/python tools/convert_brfd.py TEST.json [--out data/brfd-2hz.mcap]

Source: Coble, Huggins, Cao, Ricles, Downey, *Dataset-Friction-Damper-with-Backlash* (ARTS-Lab,
University of South Carolina, 2022–2023; github.com/ARTS-Laboratory/Dataset-Friction-Damper-with-Backlash,
CC BY-SA 4.0). Each test is a JSON object whose ``data`` is a matrix with the columns time [s],
displacement [in], friction force [kip], velocity [in/s], and two actuator forces [lb], sampled at
1024 Hz. The damper is displacement-driven by a hydraulic actuator and its force is measured by a
load cell: the force is a *sampled* measurement (``force_timing = "sampled"``), the moving mass is
small and not given, and there is no command topic.

A use of the generic converter (``identification.convert``, ``niasa convert``): the JSON's matrix is
written to a temporary ``.npz`` with named columns and converted with position scale 0.0254 m/in, force
scale 4448.2216 N/kip, the time column snapped to the 1024 Hz grid, the encoder resolution the
smallest logged step, and the test's provenance (its file name and SHA-256) in the ``stage`` record.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from identification.convert import convert  # noqa: E402
from niasa_jax.errors import NiasaError  # noqa: E402
from niasa_jax.io_utils import file_sha256  # noqa: E402

M_PER_IN = 0.0254
N_PER_KIP = 4448.2216152605
RATE_HZ = 1024.0
COLUMNS = ("t", "displacement", "friction_force", "velocity", "actuator_force_1", "actuator_force_2")
SOURCE = ("Coble, Huggins, Cao, Ricles, Downey, Dataset-Friction-Damper-with-Backlash (ARTS-Lab, 2022-2023), "
          "github.com/ARTS-Laboratory/Dataset-Friction-Damper-with-Backlash, CC BY-SA 4.0")


def read_test(path: str) -> np.ndarray:
    """The test's (n, 6+) matrix; one line naming the file and what is wrong otherwise."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError) as exc:
        raise NiasaError(f"{path}: cannot read the BRFD test ({exc})") from None
    data = np.asarray(doc.get("data") if isinstance(doc, dict) else None, dtype=float)
    if data.ndim != 2 or data.shape[1] < 4 or data.shape[0] < 2:
        raise NiasaError(f"{path}: expected a JSON object whose 'data' is a matrix of at least 4 columns "
                         "(time s, displacement in, friction force kip, velocity in/s)")
    return data


def convert_test(path: str, out: str, name: str | None = None) -> dict:
    """Write the stage log at ``out``; return :func:`identification.convert.convert`'s summary."""
    data = read_test(path)
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, os.path.splitext(os.path.basename(path))[0] + ".npz")
        np.savez(npz, **{c: data[:, k] for k, c in enumerate(COLUMNS) if k < data.shape[1]})
        meta = {
            "description": "banded rotary friction device (semi-active friction damper with backlash), displacement-driven "
                           "by a hydraulic actuator, force from a load cell",
            "dataset_source": SOURCE,
            "source": os.path.basename(path),  # the test itself, not the temporary .npz it goes through
            "source_sha256": file_sha256(path),
            "position": f"data[:, 1] of the test (displacement [in]) x {M_PER_IN} [m]",
            "force": f"data[:, 2] of the test (friction force from the load cell [kip]) x {N_PER_KIP} [N]",
        }
        return convert(npz, out, position="displacement", force="friction_force", time_column="t", rate_hz=RATE_HZ,
                       position_scale=M_PER_IN, force_scale=N_PER_KIP, name=name or "BRFD " + os.path.splitext(os.path.basename(path))[0],
                       encoder_resolution_m="auto", force_timing="sampled", metadata=meta)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("test", help="a BRFD test (.json)")
    ap.add_argument("--out", required=True, help="the MCAP stage log to write")
    args = ap.parse_args(argv)
    try:
        summary = convert_test(args.test, args.out)
    except NiasaError as exc:
        print(f"convert_brfd: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes, {summary['samples']} samples) from {args.test}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
