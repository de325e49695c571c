"""Multi-host runs: the collectives' address, and two processes on two network hosts.

The hosts are two Linux network namespaces joined by a veth pair, each with its own address, while
the machine's host name resolves to 127.0.0.1 (where JAX's default Gloo set-up advertises the
loopback address and never finishes).  Needs root and ``ip netns``; skipped where namespaces cannot
be made.
"""

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from niasa_jax.cli import main as cli_main
from niasa_jax.engine.distributed import interface_address, route_address, split_host_port
from niasa_jax.errors import NiasaError

ROOT = Path(__file__).resolve().parents[1]
SHORT = "[sim]\nrecord_s = 0.3\n"


def test_route_and_interface_addresses():
    assert route_address("127.0.0.1:1234") == "127.0.0.1"
    assert interface_address("lo") == "127.0.0.1"
    assert split_host_port("[::1]:80") == ("::1", 80)
    with pytest.raises(NiasaError, match="--collectives-interface 'no-such-if0'"):
        interface_address("no-such-if0")
    with pytest.raises(NiasaError, match="HOST:PORT"):
        split_host_port("node1")


def _ip(*args):
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    """Two network namespaces with addresses 10.x.y.1 and .2 on one veth link: (names, addresses)."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = f"{os.getpid() % 100000}"
    ns = [f"niasa-a{tag}", f"niasa-b{tag}"]
    net = f"10.{random.randint(64, 127)}.{random.randint(0, 255)}"
    addrs = [f"{net}.1", f"{net}.2"]
    made = []
    try:
        for n in ns:
            if _ip("netns", "add", n).returncode:
                pytest.skip("cannot create network namespaces here")
            made.append(n)
        veth = [f"nva{tag}", f"nvb{tag}"]
        steps = [("link", "add", veth[0], "type", "veth", "peer", "name", veth[1])]
        for n, v, a in zip(ns, veth, addrs):
            steps += [("link", "set", v, "netns", n), ("-n", n, "addr", "add", f"{a}/24", "dev", v),
                      ("-n", n, "link", "set", v, "up"), ("-n", n, "link", "set", "lo", "up")]
        for s in steps:
            r = _ip(*s)
            if r.returncode:
                pytest.skip(f"cannot set up the veth link: ip {' '.join(s)}: {r.stderr.strip()}")
        yield ns, addrs
    finally:
        for n in made:
            _ip("netns", "del", n)


def _run_pair(tmp_path, ns, addrs, extra=((), ())):
    cfgfile = tmp_path / "short.toml"
    cfgfile.write_text(SHORT)
    port = random.randint(20000, 40000)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")
    procs = []
    for i in range(2):
        cmd = ["ip", "netns", "exec", ns[i], sys.executable, "-m", "niasa_jax.cli", "montecarlo", "--trials", "700",
               "--seed", "4", "--config", str(cfgfile), "--quiet", "--out", str(tmp_path / f"p{i}.json"),
               "--coordinator", f"{addrs[0]}:{port}", "--num-processes", "2", "--process-id", str(i), *extra[i]]
        procs.append(subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    return [p.returncode for p in procs], logs


def test_two_hosts_give_the_one_process_numbers(two_hosts, tmp_path):
    """The host name resolves to 127.0.0.1 here; the collectives take the address on the route to the
    coordinator, so the two-host run finishes and process 0's JSON equals a one-process run's."""
    ns, addrs = two_hosts
    codes, logs = _run_pair(tmp_path, ns, addrs)
    assert codes == [0, 0], logs
    got = json.loads((tmp_path / "p0.json").read_text())
    assert not (tmp_path / "p1.json").exists()
    (tmp_path / "short.toml").write_text(SHORT)
    assert cli_main(["montecarlo", "--trials", "700", "--seed", "4", "--config", str(tmp_path / "short.toml"), "--quiet",
                     "--out", str(tmp_path / "one.json")]) == 0
    one = json.loads((tmp_path / "one.json").read_text())
    for key in ("trials", "seed", "config", "controllers", "reduction_pct"):
        assert got[key] == one[key], key
    assert got["processes"]["count"] == 2


def test_unreachable_collectives_fail_in_one_line_naming_address_and_option(two_hosts, tmp_path):
    """Process 1 advertises its loopback interface, which process 0 cannot reach: both processes stop
    with exit status 2 and one line naming the address and --collectives-interface, no traceback."""
    ns, addrs = two_hosts
    codes, logs = _run_pair(tmp_path, ns, addrs, extra=((), ("--collectives-interface", "lo")))
    assert codes == [2, 2], logs
    for log in logs:
        lines = [line for line in log.strip().splitlines() if not line.startswith("[Gloo]")]
        assert len(lines) == 1 and lines[0].startswith("niasa: error: "), log
        assert "127.0.0.1" in lines[0] and "--collectives-interface" in lines[0], log
        assert "Traceback" not in log
