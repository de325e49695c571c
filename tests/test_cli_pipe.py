"""A command whose output goes into a closed pipe (``niasa inspect LOG | head``) ends quietly: exit
status 141 (128 + SIGPIPE, as a shell reports it), nothing on stderr, no traceback (without the
handling in niasa_jax.cli.main: a BrokenPipeError traceback, status 1).

The pipe's read end is closed before the command starts, so its first write fails whatever the
output's size (a real ``| head`` closes it after some lines; the failing write is the same)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _into_closed_pipe(args):
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run([sys.executable, "-m", "niasa_jax.cli", *args], stdout=w, stderr=subprocess.PIPE,
                           cwd=ROOT, timeout=300)
    finally:
        os.close(w)
    return p.returncode, p.stderr.decode()


# argparse's help swallows the failed write itself (argparse.ArgumentParser._print_message) and exits 0.
@pytest.mark.parametrize("args, status", [(["--help"], 0), (["inspect", "data/example.mcap"], 141)])
def test_output_into_a_closed_pipe_ends_quietly(args, status):
    rc, err = _into_closed_pipe(args)
    assert (rc, err) == (status, "")


def test_the_same_command_into_an_open_pipe_prints_and_succeeds():
    p = subprocess.run([sys.executable, "-m", "niasa_jax.cli", "inspect", "data/example.mcap"], capture_output=True,
                       text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0 and "example.mcap" in p.stdout and "Traceback" not in p.stderr
