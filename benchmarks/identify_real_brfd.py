"""`niasa identify` on every test of a real friction device it has never seen (the BRFD dataset).

    git clone https://github.com/ARTS-Laboratory/Dataset-Friction-Damper-with-Backlash brfd
    .venv/bin/python benchmarks/identify_real_brfd.py --data brfd/data [--match TEXT] [--limit N]
        [--out benchmarks/results/identify_real_brfd.json]

The banded rotary friction device (Coble, Huggins, Cao, Ricles, Downey, ARTS-Lab 2022–2023, CC BY-SA
4.0; ``tools/convert_brfd.py``) is a semi-active friction damper with backlash, displacement-driven by a
hydraulic actuator, its force from a load cell, sampled at 1024 Hz: kN forces, a 1.5 µm displacement
step, an unknown small moving mass, no command topic. Its friction is not Dahl's (asymmetric levels,
lost motion, a band brake's own compliance), so what the identifier owes it is an honest verdict: a
nominal that is *usable* only where the model explains the force, and one line, never a traceback,
on a log it does not expect.

Every ``*.json`` test under ``--data`` (a checkout of the dataset; a test missing from a partial copy
is skipped) is converted by ``tools/convert_brfd.py`` into a stage log and identified with the
defaults through the CLI's own entry point in this process (``niasa_jax.cli.main``): its exit code,
stderr error lines, and from the JSON the nominal's verdict, the force error, the fit check's
unexplained force (% of F̂_C) and the failed checks. Targets (issue 21): 0 tracebacks, every exit 2 one
line, and no nominal usable at a force error beyond the fit check's threshold.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tools"))
sys.path.insert(0, HERE)

from identify_fuzz import reason_key, run_cli  # noqa: E402


def tests_under(root: str, match: str | None) -> list[str]:
    paths = sorted(glob.glob(os.path.join(root, "**", "*.json"), recursive=True))
    return [p for p in paths if match is None or match in p]


def row_of(path: str, root: str, workdir: str) -> dict:
    from convert_brfd import convert_test

    from niasa_jax.errors import NiasaError

    from niasa_jax.io_utils import file_sha256

    name = os.path.relpath(path, root)
    log = os.path.join(workdir, "test.mcap")
    row: dict = {"test": name, "sha256": file_sha256(path)}
    try:
        conv = convert_test(path, log)
    except NiasaError as exc:
        return {**row, "converted": False, "convert_error": str(exc)}
    row.update(converted=True, samples=conv["samples"], duration_s=conv["duration_s"])
    out = os.path.join(workdir, "test.out.json")
    if os.path.exists(out):
        os.remove(out)
    t0 = time.perf_counter()
    r = run_cli(["identify", log, "--out", out, "--no-plot", "--quiet"])
    row.update(seconds=time.perf_counter() - t0, rc=r["rc"], traceback=r["traceback"], error_lines=len(r["error_lines"]),
               error=r["error"], error_kind=reason_key(r["error"]) if r["error"] else None)
    if r["rc"] == 0:
        with open(out) as f:
            doc = json.load(f)
        fc = (doc.get("diagnostics") or {}).get("fit_check") or {}
        ps = doc.get("parameters") or {}
        row.update(
            usable=bool(doc["nominal"]["usable"]),
            method=doc.get("method"),
            reversals=(doc.get("log") or {}).get("reversals"),
            moves=(doc.get("log") or {}).get("moves"),
            relative_force_error=(doc.get("fit") or {}).get("relative_error"),
            fit_check_unexplained_rel_f_c=fc.get("value"),
            fit_check_passed=fc.get("passed"),
            fit_check_follows=fc.get("follows"),
            sigma_identified=(ps.get("sigma") or {}).get("identified"),
            f_c_identified=(ps.get("f_c") or {}).get("identified"),
            sigma_N_per_m=(ps.get("sigma") or {}).get("value"),
            f_c_N=(ps.get("f_c") or {}).get("value"),
            failed_checks=doc["nominal"].get("failed_checks"),
            reason=doc["nominal"]["reason"],
        )
    return row


def summarise(rows: list[dict]) -> dict:
    fitted = [r for r in rows if r.get("rc") == 0]
    usable = [r for r in fitted if r.get("usable")]
    worst = max((r["relative_force_error"] for r in usable if r.get("relative_force_error") is not None), default=None)
    return {
        "tests": len(rows),
        "distinct_tests": len({r["sha256"] for r in rows}),
        "converted": sum(bool(r.get("converted")) for r in rows),
        "exit_0": len(fitted),
        "exit_2": sum(r.get("rc") == 2 for r in rows),
        "tracebacks": sum(r.get("traceback") is not None for r in rows),
        "exit_2_not_one_line": sum(r.get("rc") == 2 and r.get("error_lines") != 1 for r in rows),
        "usable": len(usable),
        "usable_worst_relative_force_error": worst,
        "refused_by_fit_check": sum(r.get("fit_check_passed") is False for r in fitted),
        "force_error_range": [min((r["relative_force_error"] for r in fitted), default=None),
                              max((r["relative_force_error"] for r in fitted), default=None)],
        "fit_check_range": [min((r["fit_check_unexplained_rel_f_c"] for r in fitted if r.get("fit_check_unexplained_rel_f_c") is not None), default=None),
                            max((r["fit_check_unexplained_rel_f_c"] for r in fitted if r.get("fit_check_unexplained_rel_f_c") is not None), default=None)],
        "error_kinds": sorted({r["error_kind"] for r in rows if r.get("error_kind")}),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the dataset's data folder (a checkout of Dataset-Friction-Damper-with-Backlash)")
    ap.add_argument("--match", default=None, help="only tests whose path contains this text")
    ap.add_argument("--limit", type=int, default=None, help="at most this many tests")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_real_brfd.json"))
    args = ap.parse_args(argv)
    from niasa_jax.io_utils import write_json_atomic

    paths = tests_under(args.data, args.match)[: args.limit]
    if not paths:
        print(f"identify_real_brfd: error: no *.json test under {args.data}", file=sys.stderr)
        return 2
    rows, t0 = [], time.perf_counter()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as work:
        for i, p in enumerate(paths):
            row = row_of(p, args.data, work)
            rows.append(row)
            verdict = ("traceback" if row.get("traceback") else f"exit {row.get('rc')}" if row.get("rc") != 0 else
                       ("usable" if row.get("usable") else "not usable"))
            err = row.get("relative_force_error")
            print(f"[{i + 1}/{len(paths)}] {row['test']}: {row.get('samples', '?')} samples, {verdict}"
                  + (f", force error {100 * err:.1f} %" if err is not None else "")
                  + (f", fit check {100 * row['fit_check_unexplained_rel_f_c']:.1f} % of F_C" if row.get("fit_check_unexplained_rel_f_c") is not None else "")
                  + f" ({row.get('seconds', 0.0):.1f} s)", flush=True)
    summary = summarise(rows)
    doc = {"dataset": "Dataset-Friction-Damper-with-Backlash (ARTS-Lab), CC BY-SA 4.0", "rows": rows, "summary": summary,
           "seconds": time.perf_counter() - t0, "cpu_count": os.cpu_count(), "load_average": [load0, os.getloadavg()[0]]}
    write_json_atomic(args.out, json.loads(json.dumps(doc, default=float)))
    print(json.dumps(summary, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
