"""The ``niasa`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only dispatches.  Modules are imported lazily so that ``niasa --help`` is instant and so
that the XLA flags below are set before JAX initialises.

User errors (:class:`niasa_jax.errors.NiasaError`) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "montecarlo": ("niasa_jax.commands.montecarlo", "fleet-wide Monte Carlo of move-and-settle trials, PID vs PID + NIASA"),
    "paper": ("niasa_jax.commands.paper", "reproduce the paper's simulations and experiment (figures, JSON, report)"),
    "log": ("identification.commands.log", "simulate moves and write them as an MCAP stage log"),
    "inspect": ("identification.commands.inspect", "summarise an MCAP stage log: topics, rate, gaps, ranges, reversals"),
    "identify": ("identification.commands.identify", "fit the friction model (sigma, F_C, ...) to MCAP stage logs"),
    "demo": ("niasa_jax.commands.demo", "the whole pipeline on the bundled example: identify, then Monte Carlo"),
}


def configure_jax_host(num_cpu_devices: int | None = None) -> None:
    """Split the host CPU into one XLA device per core, prefer 512-bit vectors, enable float64.

    One XLA CPU device runs an elementwise batch loop on one core (``shared/JAX-CPU-NOTES.md``), so
    the batch engine shards trials over host devices.  On an AVX-512 CPU XLA still emits 256-bit
    vectors unless told otherwise; 512 gives the scan body +20 % (``benchmarks/roofline.py``) and
    the same bits (tested).  The flags only work before JAX initialises; whatever the user already
    set in ``XLA_FLAGS`` is respected.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        if num_cpu_devices is None:
            num_cpu_devices = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        flags += f" --xla_force_host_platform_device_count={num_cpu_devices}"
    if "xla_cpu_prefer_vector_width" not in flags and _cpu_has_avx512():
        flags += " --xla_cpu_prefer_vector_width=512"
    os.environ["XLA_FLAGS"] = flags.strip()
    import jax

    jax.config.update("jax_enable_x64", True)


def _cpu_has_avx512() -> bool:
    """Whether this (Linux) CPU has AVX-512F; False where /proc/cpuinfo cannot tell."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return " avx512f " in line + " "
    except OSError:
        pass
    return False


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``niasa montecarlo: error: ... (see --help)``), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="niasa", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a command not built yet
            if exc.name and module.startswith(exc.name):
                p.set_defaults(_missing=True)
                continue
            raise
        mod.add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    configure_jax_host()
    from niasa_jax.errors import NiasaError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "_missing", False):
        print(f"niasa: error: command '{args.command}' is not available in this build", file=sys.stderr)
        return 2
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except NiasaError as exc:
        print(f"niasa: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("niasa: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
