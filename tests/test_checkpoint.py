"""Checkpoint directories (issue 14, item 5): the resume that used to mis-place chunks, the lock that
keeps a second run out, and the verification of every reused chunk.

The failure as reported: two ``niasa montecarlo --trials 60000 --seed 4 --checkpoint DIR`` started
a few seconds apart both exited 0, the second with a wrong PID mean (169.5 ms against 208.6 ms).
Reproduced here before the fix (second run started when the first had finished 4 PID chunks: PID
mean 113.8 ms, median 35.1 ms, "computed": 33 chunks of a 4-chunk layout).  The cause was the
resume path (see niasa_jax/checkpoint.py): the missing chunks were recomputed as one list whose
chunk size ``padded_chunk_size`` chose for *that* length (11,264 for the 44,640 trials left of
60,000; the run's chunks are 15,360), but each result was placed at ``missing[offset // 15360]``:
trials at wrong positions, uninitialised memory in the statistics, wrong chunk files saved.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from niasa_jax.engine.checkpoint import LOCKFILE, DirectoryLock
from niasa_jax.cli import main as cli_main
from niasa_jax.config import load_config
from niasa_jax.errors import NiasaError
from niasa_jax.engine.fleet import ALL_FIELDS, run_study
from niasa_jax.engine.batch import padded_chunk_size, summarize

ROOT = Path(__file__).resolve().parents[1]


def cfg_short(**sim):
    return load_config(overrides={"sim": {"record_s": 0.2, **sim}})


def test_resume_whose_missing_trials_pad_differently_gives_the_fresh_numbers(tmp_path):
    """25,610 trials in chunks of 2,048 on one device; chunk 0 kept, the other 12 lost.  The 23,562
    missing trials alone would be padded to chunks of 512 (the old resume then put them at the
    2,048-chunk offsets).  Now the resumed arrays equal a fresh run's, bit for bit."""
    dev = [jax.devices()[0]]
    cfg = cfg_short(chunk_size=4096, record_s=0.16)  # 6 ms past the profile end: cheap, and every array still compared
    n, seed = 25610, 5
    assert padded_chunk_size(4096, n, 1) == 2048 and padded_chunk_size(2048, n - 2048, 1) == 512  # the trap
    ck = tmp_path / "ck"
    first = run_study(cfg, ["niasa"], n, seed, devices=dev, checkpoint=ck, keep_trials=True)
    assert first["chunks"] == {"computed": 13, "reused": 0, "size": 2048}
    for f in ck.glob("niasa-*.npz"):
        if f.name != "niasa-000000.npz":
            f.unlink()
    again = run_study(cfg, ["niasa"], n, seed, devices=dev, checkpoint=ck, keep_trials=True)
    assert again["chunks"] == {"computed": 12, "reused": 1, "size": 2048}
    for k in ("settle_time", "settle_index"):
        np.testing.assert_array_equal(again["per_trial"]["niasa"][k], first["per_trial"]["niasa"][k])
    ref = run_study(cfg, ["niasa"], n, seed, devices=dev, keep_trials=ALL_FIELDS)["per_trial"]["niasa"]
    np.testing.assert_array_equal(again["per_trial"]["niasa"]["settle_index"], ref["settle_index"])
    assert again["stats"]["niasa"].summary() == summarize(ref, again["tolerances_nm"])


def test_second_run_on_a_directory_in_use_refuses_with_a_clear_message(tmp_path, capsys):
    ck = tmp_path / "ck"
    ck.mkdir()
    holder = DirectoryLock(ck, "checkpoint directory").acquire()  # another run holds it (another open file)
    try:
        rc = cli_main(["montecarlo", "--trials", "16", "--quiet", "--checkpoint", str(ck),
                       "--config", str(_toml(tmp_path))])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1
        assert "in use by another run" in err[0] and str(ck) in err[0] and f"process {os.getpid()}" in err[0]
        assert not list(ck.glob("*.npz"))
    finally:
        holder.release()
    assert (ck / LOCKFILE).read_text() == ""  # a clean release leaves an empty lock file
    assert cli_main(["montecarlo", "--trials", "16", "--quiet", "--checkpoint", str(ck),
                     "--config", str(_toml(tmp_path))]) == 0


def _toml(tmp_path):
    f = tmp_path / "short.toml"
    f.write_text("[sim]\nrecord_s = 0.2\n")
    return f


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    """A holder killed with SIGKILL: the kernel dropped its flock; the next run takes the directory and says so."""
    ck = tmp_path / "ck"
    ck.mkdir()
    code = ("import sys, time; from niasa_jax.checkpoint import DirectoryLock; "
            f"DirectoryLock({str(ck)!r}).acquire(); print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=ROOT, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(NiasaError, match=f"in use by another run \\(process {p.pid} "):
            DirectoryLock(ck, "checkpoint directory").acquire()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        p.kill()
    notes = []
    lock = DirectoryLock(ck, "checkpoint directory", note=notes.append).acquire()
    lock.release()
    assert len(notes) == 1 and f"left locked by process {p.pid}" in notes[0] and "taking it over" in notes[0]


def test_every_reused_chunk_is_verified(tmp_path):
    """Chunk files that are not this run's chunk, whole, are recomputed (with a note), whatever the lock says:
    another run's chunk, another chunk's file, another controller's, a truncated file, tampered values."""
    cfg = cfg_short(chunk_size=512)
    n = 3000  # 3 chunks of 1024 on the two test devices
    ck, other = tmp_path / "ck", tmp_path / "other"
    ref = run_study(cfg, ["pid", "niasa"], n, 7, checkpoint=ck, keep_trials=True)
    run_study(cfg, ["pid", "niasa"], n, 8, checkpoint=other, keep_trials=True)  # another seed: another run
    data = {f.name: f.read_bytes() for f in ck.glob("*.npz")}
    (ck / "pid-000000.npz").write_bytes((other / "pid-000000.npz").read_bytes())  # another run's
    (ck / "pid-000001.npz").write_bytes(data["pid-000002.npz"])  # another chunk's
    (ck / "niasa-000000.npz").write_bytes(data["pid-000000.npz"])  # another controller's
    (ck / "niasa-000001.npz").write_bytes(data["niasa-000001.npz"][:-300])  # cut short
    with np.load(ck / "niasa-000002.npz") as z:
        fields = {k: z[k].copy() for k in z.files}
    fields["settle_index"][5, 0] += 8  # one trial's settle index changed, the record kept
    fields["settle_time"][5, 0] += 8 / 8000
    with open(ck / "niasa-000002.npz", "wb") as f:
        np.savez(f, **fields)
    notes = []
    again = run_study(cfg, ["pid", "niasa"], n, 7, checkpoint=ck, note=notes.append, keep_trials=True)
    assert again["chunks"]["computed"] == 5 and again["chunks"]["reused"] == 1
    text = "\n".join(notes)
    for name, why in (("pid-000000", "another run identity"), ("pid-000001", "another chunk/first"),
                      ("niasa-000000", "another controller"), ("niasa-000001", "unreadable"),
                      ("niasa-000002", "corrupt")):
        assert any(name in m and why in m for m in notes), (name, why, text)
    for c in ("pid", "niasa"):
        np.testing.assert_array_equal(again["per_trial"][c]["settle_time"], ref["per_trial"][c]["settle_time"])
        assert again["stats"][c].summary() == ref["stats"][c].summary()


def test_checkpoint_of_the_old_unverifiable_format_is_refused(tmp_path):
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "manifest.json").write_text(json.dumps({"format": "niasa-checkpoint-1", "identity": {}, "layout": {}}))
    with pytest.raises(NiasaError, match="niasa-checkpoint-1"):
        run_study(cfg_short(), ["pid"], 10, 0, checkpoint=ck, keep_trials=True)


def test_two_cli_runs_on_one_checkpoint_directory(tmp_path):
    """The issue's experiment, scaled down: a second run started while the first is computing (the first
    is held with SIGSTOP after its first chunk, so the overlap is certain) refuses (exit 2, one line naming
    the directory and the holder); the first, resumed, ends with the clean run's numbers."""
    f = _toml(tmp_path)
    ck, out = tmp_path / "ck", tmp_path / "first.json"
    cmd = [sys.executable, "-m", "niasa_jax.cli", "montecarlo", "--trials", "3072", "--seed", "4", "--config", str(f),
           "--chunk-size", "512", "--quiet", "--checkpoint", str(ck)]
    first = subprocess.Popen(cmd + ["--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        t0 = time.time()
        while not list(ck.glob("*.npz")) and first.poll() is None and time.time() - t0 < 120:
            time.sleep(0.005)
        os.kill(first.pid, signal.SIGSTOP)
        assert first.poll() is None, "the first run ended before the second could start"
        second = subprocess.run(cmd + ["--out", str(tmp_path / "second.json")], cwd=ROOT, capture_output=True,
                                text=True, timeout=120)
        os.kill(first.pid, signal.SIGCONT)
        log = first.communicate(timeout=300)[0].decode()
    finally:
        first.kill()
    assert second.returncode == 2, second.stderr
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and "in use by another run" in err[0] and str(ck) in err[0] and f"process {first.pid}" in err[0]
    assert not (tmp_path / "second.json").exists()
    assert first.returncode == 0, log
    got = json.loads(out.read_text())
    res = run_study(load_config(f), ["pid", "niasa"], 3072, 4, keep_trials=ALL_FIELDS)
    assert got["controllers"] == json.loads(json.dumps({c: summarize(res["per_trial"][c], res["tolerances_nm"])
                                                        for c in ("pid", "niasa")}))
