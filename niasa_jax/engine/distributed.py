"""Many processes, many hosts: ``jax.distributed`` with Gloo collectives on the network that reaches the coordinator.

JAX's CPU client builds its Gloo collectives from the host name alone (jaxlib's
``make_gloo_tcp_collectives`` without ``hostname=``/``interface=``): where the host name resolves to
127.0.0.1 — many VMs, Debian-style ``/etc/hosts`` — every process advertises the loopback address
to the others, the coordinator handshake works, and the first all-gather times out with
``Connection refused, remote=[127.0.0.1]``.  :func:`initialize` instead

1. chooses the address the collectives listen on: the local address of the route to the
   coordinator (:func:`route_address`, the network that demonstrably connects this host to process
   0), or the IPv4 address of an interface named by the user (``--collectives-interface``);
2. starts ``jax.distributed`` and registers, through the public ``jax.extend.backend``
   ``register_backend_factory``, a CPU backend whose Gloo collectives jaxlib builds with that
   ``hostname=`` (or ``interface=``): no JAX internals are patched;
3. checks before any work that every process can open a TCP connection to every other's advertised
   address (:func:`check_reachable`, the connections Gloo will make), and turns a failure into one
   :class:`~niasa_jax.errors.NiasaError` line naming the processes, the address and the option,
   on every process, within seconds instead of a traceback after a collective's timeout.

Host-side set-up only; call it before JAX touches a device.
"""

from __future__ import annotations

import fcntl
import socket
import struct
import threading
from typing import Any

from ..errors import NiasaError

OPTION = "--collectives-interface"
_KEY = "niasa/collectives"


def split_host_port(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) -> (host, port); refuses anything else with the option's name."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise NiasaError(f"--coordinator must be HOST:PORT (the address of process 0 and a free TCP port), got '{address}'")
    return host.strip("[]"), int(port)


def route_address(coordinator: str) -> str:
    """This host's address on the route to ``coordinator`` (``HOST:PORT``): what the kernel would use
    as the source of a packet to it.  A UDP ``connect`` sends nothing; it only picks the route."""
    host, port = split_host_port(coordinator)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise NiasaError(f"--coordinator host '{host}' does not resolve ({exc.strerror})") from None
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        try:
            s.connect(sockaddr)
        except OSError as exc:
            raise NiasaError(f"no route from this host to --coordinator {coordinator} ({exc.strerror})") from None
        return s.getsockname()[0]


def interface_address(name: str) -> str:
    """The IPv4 address of network interface ``name`` (Linux ``SIOCGIFADDR``)."""
    SIOCGIFADDR = 0x8915
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            packed = fcntl.ioctl(s.fileno(), SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
        except OSError:
            names = ", ".join(n for _, n in socket.if_nameindex())
            raise NiasaError(f"{OPTION} '{name}' is not a network interface with an IPv4 address on this host "
                             f"(interfaces: {names})") from None
    return socket.inet_ntoa(packed[20:24])


def check_reachable(client: Any, process_id: int, num_processes: int, address: str, how: str,
                    timeout_s: float = 60.0) -> None:
    """Every process listens on ``address`` (an ephemeral port), publishes it through the coordinator's
    key-value store and opens a TCP connection to every other process's; the outcomes are shared, so
    every process raises the same one-line :class:`NiasaError` if any pair cannot connect.

    ``how`` says how ``address`` was chosen (for the message).  The Gloo collectives later listen on
    the same address: a pair that connects here is a pair Gloo can connect.
    """
    ms = int(timeout_s * 1000)
    with socket.socket(socket.AF_INET6 if ":" in address else socket.AF_INET, socket.SOCK_STREAM) as server:
        try:
            server.bind((address, 0))
        except OSError as exc:
            raise NiasaError(f"process {process_id} cannot listen on {address} ({how}): {exc.strerror}; "
                             f"name the interface that connects the hosts with {OPTION} NAME") from None
        server.listen(max(8, num_processes))
        server.settimeout(0.2)
        done = threading.Event()

        def accept() -> None:
            while not done.is_set():
                try:
                    conn, _ = server.accept()
                    conn.close()
                except (socket.timeout, OSError):
                    continue

        acceptor = threading.Thread(target=accept, daemon=True)
        acceptor.start()
        port = server.getsockname()[1]
        client.key_value_set(f"{_KEY}/address/{process_id}", f"{address}|{port}|{how}")
        failures = []
        for q in range(num_processes):
            if q == process_id:
                continue
            peer, peer_port, peer_how = client.blocking_key_value_get(f"{_KEY}/address/{q}", ms).split("|", 2)
            try:
                socket.create_connection((peer, int(peer_port)), timeout=min(10.0, timeout_s)).close()
            except OSError as exc:
                failures.append(f"process {process_id} (at {address}) cannot connect to process {q}'s collectives at "
                                f"{peer}:{peer_port} ({peer_how}): {exc.strerror or exc}")
        client.key_value_set(f"{_KEY}/result/{process_id}", "; ".join(failures) or "ok")
        try:
            client.wait_at_barrier(f"{_KEY}/checked", ms)
        finally:
            done.set()
            acceptor.join()
    bad = [r for r in (client.blocking_key_value_get(f"{_KEY}/result/{q}", ms) for q in range(num_processes)) if r != "ok"]
    if bad:
        raise NiasaError(f"{bad[0]}{' (and more)' if len(bad) > 1 or ';' in bad[0] else ''}; start every process with "
                         f"{OPTION} NAME naming its interface on the network that connects the hosts, and let TCP "
                         "through between them (docs/fleet.md)")


def initialize(coordinator: str, num_processes: int, process_id: int, *, interface: str | None = None,
               timeout_s: float = 300.0) -> str:
    """Join a ``num_processes``-process run whose process 0 serves ``coordinator``; returns the address
    this process's collectives listen on.  See the module docstring."""
    import jax
    from jax.extend.backend import register_backend_factory

    if interface is not None:
        address, how = interface_address(interface), f"{OPTION} {interface}"
    else:
        address = route_address(coordinator)
        how = f"the route to --coordinator {coordinator}"
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=int(timeout_s))
    except Exception as exc:  # noqa: BLE001 - any failure to connect is the user's to fix
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
        raise NiasaError(f"could not join the run at --coordinator {coordinator} as process {process_id} of "
                         f"{num_processes}: {first}") from None
    client = _distributed_client()
    check_reachable(client, process_id, num_processes, address, how, timeout_s=min(timeout_s, 120.0))
    register_backend_factory("cpu", lambda: _cpu_client(client, address, interface), priority=0, fail_quietly=False)
    return address


def _distributed_client() -> Any:
    """The client ``jax.distributed.initialize`` made (JAX keeps it in its module state; read only)."""
    from jax._src import distributed as jax_distributed

    client = getattr(getattr(jax_distributed, "global_state", None), "client", None)
    if client is None:
        raise NiasaError("jax.distributed did not start a client (unexpected JAX version?); "
                         "multi-process runs need jax >= 0.7")
    return client


def _cpu_client(client: Any, address: str, interface: str | None) -> Any:
    """JAX's CPU client, with Gloo collectives bound to ``address`` (or ``interface``)."""
    from jax._src import xla_bridge
    from jax._src.lib import _jax

    gloo = _jax.make_gloo_tcp_collectives(distributed_client=client, interface=interface) if interface else \
        _jax.make_gloo_tcp_collectives(distributed_client=client, hostname=address)
    return xla_bridge.make_cpu_client(collectives=gloo)
