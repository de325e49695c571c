"""Load speed of a 1,000,000-sample ROS 2 stage log: ``load_log`` vs ``mcap_ros2`` message by message.

Writes the log (JointState states + commands, zstd) to a temporary directory, times
``identification.load_log`` (vectorised) and the reference path (``make_reader`` +
``mcap_ros2.decoder.DecoderFactory`` + ``iter_decoded_messages``) in the same run, checks that both
give identical arrays, prints a table and writes JSON.

    .venv/bin/python benchmarks/load_speed.py [--samples 1000000] [--out benchmarks/results/load_speed.json]
    .venv/bin/python benchmarks/load_speed.py --baseline main --skip-reference   # this reader vs main's

``--baseline REF`` also times the reader and writer of git revision REF (``identification/mcap/``, or
before it ``identification/logs.py``, ``_cdr.py``, ``_validate.py``, extracted into a temporary
package): its ``write_log`` once on the
same signals, and its ``load_log`` interleaved with this one (best of ``--repeats`` each) on this
writer's file and on its own writer's file (before = REF's reader on REF's file; after = this
reader on this file), and reports the ratios.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from identification.mcap import load_log, write_log  # noqa: E402
from niasa_jax.io_utils import write_json_atomic  # noqa: E402


def reference_load(path: str) -> dict[str, np.ndarray]:
    """Decode every message with mcap_ros2 (the library's own way); arrays by topic."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    t, x, f, tc, c = [], [], [], [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic == "/stage/joint_states":
                t.append(message.log_time)
                x.append(msg.position[0])
                f.append(msg.effort[0])
            elif channel.topic == "/stage/joint_commands":
                tc.append(message.log_time)
                c.append(msg.position[0])
    return {"t_ns": np.array(t, np.int64), "position": np.array(x), "force": np.array(f), "command": np.array(c)}


def baseline_loader(ref: str, where: str):
    """The reader and writer of git revision ``ref`` (its ``identification.mcap`` package, or the
    ``identification.logs`` module before it), imported from a copy under ``where``."""
    import importlib
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    pkg = os.path.join(where, "baseline_reader")
    os.makedirs(pkg)
    listed = subprocess.run(["git", "-C", root, "ls-tree", "--name-only", f"{ref}:identification/mcap"], capture_output=True, text=True)
    if listed.returncode == 0:
        names, module = [n for n in listed.stdout.split() if n.endswith(".py")], "baseline_reader"
        folder = "identification/mcap"
    else:
        open(os.path.join(pkg, "__init__.py"), "w").close()
        names, module, folder = ["logs.py", "_cdr.py", "_validate.py"], "baseline_reader.logs", "identification"
    for name in names:
        src = subprocess.run(["git", "-C", root, "show", f"{ref}:{folder}/{name}"], check=True, capture_output=True).stdout
        with open(os.path.join(pkg, name), "wb") as fh:
            fh.write(src)
    sys.path.insert(0, where)
    return importlib.import_module(module)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3, help="load_log timings (best is reported)")
    ap.add_argument("--skip-reference", action="store_true", help="do not run the slow mcap_ros2 decode")
    ap.add_argument("--baseline", default=None, metavar="REF", help="also time the reader (interleaved) and writer of git revision REF")
    ap.add_argument("--out", default=os.path.join("benchmarks", "results", "load_speed.json"))
    args = ap.parse_args(argv)

    n = args.samples
    rng = np.random.default_rng(0)
    t = np.arange(n) / 1000.0
    position = np.cumsum(rng.normal(scale=1e-6, size=n))
    force = rng.normal(scale=10.0, size=n)
    command = position + rng.normal(scale=1e-7, size=n)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "stage.mcap")
        t0 = time.perf_counter()
        write_log(path, t, position, force, command, t0_ns=1_700_000_000_000_000_000)
        write_s = time.perf_counter() - t0
        size = os.path.getsize(path)

        base = baseline_loader(args.baseline, d) if args.baseline else None
        base_load = None if base is None else base.load_log
        base_write_s = None
        if base is not None:
            t0 = time.perf_counter()
            base.write_log(os.path.join(d, "baseline.mcap"), t, position, force, command, t0_ns=1_700_000_000_000_000_000)
            base_write_s = time.perf_counter() - t0
        times, base_times, base_own_times = [], [], []
        for _ in range(args.repeats):
            if base_load is not None:
                for p, into in ((path, base_times), (os.path.join(d, "baseline.mcap"), base_own_times)):
                    t0 = time.perf_counter()
                    base_log = base_load(p)
                    into.append(time.perf_counter() - t0)
                    assert np.array_equal(base_log.position, position) and np.array_equal(base_log.force, force)
                    del base_log
            t0 = time.perf_counter()
            log = load_log(path)
            times.append(time.perf_counter() - t0)
        ours = min(times)
        assert np.array_equal(log.position, position) and np.array_equal(log.force, force)
        assert np.array_equal(log.command, command) and np.array_equal(log.t, t)

        ref_s = None
        agree = None
        if not args.skip_reference:
            t0 = time.perf_counter()
            ref = reference_load(path)
            ref_s = time.perf_counter() - t0
            agree = bool(
                np.array_equal(ref["position"], log.position)
                and np.array_equal(ref["force"], log.force)
                and np.array_equal(ref["command"], log.command)
                and np.array_equal(ref["t_ns"] - ref["t_ns"][0], np.rint(log.t * 1e9).astype(np.int64))
            )
            if not agree:
                print("MISMATCH between load_log and mcap_ros2", file=sys.stderr)

    result = {
        "samples": n,
        "messages": 2 * n,
        "file_mb": size / 1e6,
        "write_s": write_s,
        "load_log_s": ours,
        "load_log_all_s": times,
        "baseline": None if not base_times else {
            "ref": args.baseline, "write_log_s": base_write_s, "write_ratio_this_to_baseline": write_s / base_write_s,
            "load_log_this_file_s": min(base_times), "load_log_this_file_all_s": base_times,
            "load_log_own_file_s": min(base_own_times), "load_log_own_file_all_s": base_own_times,
            "load_ratio_same_file": ours / min(base_times), "load_ratio_before_after": ours / min(base_own_times)},
        "mcap_ros2_s": ref_s,
        "speedup": (ref_s / ours) if ref_s else None,
        "agree": agree,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    print(f"{'what':<34}{'seconds':>10}")
    print(f"{'write_log (1 msg/sample, 2 topics)':<34}{write_s:>10.3f}")
    print(f"{'load_log (vectorised)':<34}{ours:>10.3f}")
    if base_times:
        print(f"{'write_log at ' + args.baseline:<34}{base_write_s:>10.3f}   (this / baseline = {write_s / base_write_s:.3f})")
        print(f"{'load_log at ' + args.baseline + ', this file':<34}{min(base_times):>10.3f}   (this / baseline = {ours / min(base_times):.3f})")
        print(f"{'load_log at ' + args.baseline + ', its file':<34}{min(base_own_times):>10.3f}   (this / baseline = {ours / min(base_own_times):.3f})")
    if ref_s is not None:
        print(f"{'mcap_ros2 message by message':<34}{ref_s:>10.3f}")
        print(f"speed-up {ref_s / ours:.0f}x, arrays agree: {agree}, file {size / 1e6:.1f} MB")
    write_json_atomic(args.out, result)
    return 0 if agree in (None, True) else 1


if __name__ == "__main__":
    sys.exit(main())
