"""The ``niasa`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only dispatches.  Only the module of the command being run is imported, and JAX only once
that command runs (:func:`niasa_jax.runtime.configure` sets the XLA flags, float64 and the
persistent compilation cache first), so ``niasa --help``, ``niasa COMMAND --help`` and usage errors
never import JAX.

User errors (:class:`niasa_jax.errors.NiasaError`) print one line and exit with status 2; output into
a closed pipe (``| head``) ends quietly with status 141.
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "montecarlo": ("niasa_jax.cli.commands.montecarlo", "fleet-wide Monte Carlo of move-and-settle trials, PID vs PID + NIASA"),
    "paper": ("niasa_jax.cli.commands.paper", "reproduce the paper's simulations and experiment (figures, JSON, report)"),
    "log": ("niasa_jax.cli.commands.log", "simulate moves and write them as an MCAP stage log"),
    "convert": ("niasa_jax.cli.commands.convert", "a CSV, NumPy (.npy/.npz) or MATLAB (.mat) table of samples -> an MCAP stage log"),
    "inspect": ("niasa_jax.cli.commands.inspect", "summarise an MCAP stage log: topics, rate, gaps, ranges, reversals"),
    "identify": ("niasa_jax.cli.commands.identify", "fit the friction model (sigma, F_C, ...) to MCAP stage logs"),
    "robustness": ("niasa_jax.cli.commands.robustness", "settling when friction is not Dahl: mismatch x tau_d maps per truth"),
    "tune": ("niasa_jax.cli.commands.tune", "tau_d, sigma_hat, F_C_hat (and gains) for the fleet by gradient, checked on a hold-out"),
    "validate": ("niasa_jax.cli.commands.validate", "replay a log through the identified plant (closed or open loop) and compare"),
    "demo": ("niasa_jax.cli.commands.demo", "the whole pipeline on the bundled example: identify, then Monte Carlo"),
}

CACHE_HELP = ("do not use the persistent JAX compilation cache (default: on, in $XDG_CACHE_HOME/niasa-jax/jax-compile; "
              "NIASA_COMPILE_CACHE=DIR moves it, NIASA_COMPILE_CACHE=0 turns it off)")


def configure_jax_host(num_cpu_devices: int | None = None, compile_cache: bool = True) -> None:
    """One XLA device per core, float64 and the compilation cache (:func:`niasa_jax.runtime.configure`)."""
    from ..runtime import configure

    configure(compile_cache, num_cpu_devices=num_cpu_devices)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``niasa montecarlo: error: ... (see --help)``), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        sys.exit(2)


def _command_in(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (its first non-option word), if it is one."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported to add its options (None: none is)."""
    parser = OneLineParser(prog="niasa", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        if name != command:
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a command not built yet
            if exc.name and module.startswith(exc.name):
                p.set_defaults(_missing=True)
                continue
            raise
        mod.add_arguments(p)
        p.add_argument("--no-compile-cache", action="store_true", help=CACHE_HELP)
    return parser


#: commands whose process ends without Python's finalization once they have returned (:func:`entry`)
FAST_EXIT = frozenset({"identify"})


def entry() -> int:
    """The ``niasa`` process (``python -m niasa_jax.cli``): :func:`main` on ``sys.argv``, the status.

    After a command of :data:`FAST_EXIT` the process ends at once (``os._exit``) once the standard
    streams are flushed and the ``atexit`` handlers have run: the interpreter's own finalization
    (every module's objects, JAX's and XLA's, a log's arrays) took 0.4 s of a ``niasa identify``
    process and leaves nothing the command wrote.  Its outputs are written and closed by then
    (atomic renames); its threads are daemons.  In-process callers use :func:`main`, which returns."""
    rc = main()
    if _command_in(sys.argv[1:]) in FAST_EXIT:
        import atexit

        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (OSError, ValueError):  # a closed stream: the ordinary exit reports it
            return rc
        atexit._run_exitfuncs()
        os._exit(rc)
    return rc


def main(argv: list[str] | None = None) -> int:
    """Run ``niasa ARGV``; the exit status.

    A closed standard output (``niasa inspect LOG | head``) ends the command quietly with status
    141 (128 + SIGPIPE: what a shell reports for a program a closed pipe stopped): Python ignores
    SIGPIPE, so the write raises BrokenPipeError instead, here or at the final flush.
    """
    try:
        try:
            return _main(argv)
        finally:  # also after argparse's --help (SystemExit): a closed pipe fails here, not at the interpreter's exit
            sys.stdout.flush()
    except BrokenPipeError:
        # Python's documented pattern (signal module docs, "Note on SIGPIPE"): point stdout at devnull,
        # so that the interpreter's own flush at exit does not fail a second time.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
            pass  # stdout is not a file descriptor (an in-process caller's capture): nothing to flush
        return 141


def _main(argv: list[str] | None) -> int:
    from ..errors import NiasaError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "_missing", False):
        print(f"niasa: error: command '{args.command}' is not available in this build", file=sys.stderr)
        return 2
    os.environ.setdefault("MPLBACKEND", "Agg")  # files only, no windows
    configure_jax_host(compile_cache=not getattr(args, "no_compile_cache", False))
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except NiasaError as exc:
        print(f"niasa: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise
    except OSError as exc:  # a path the user gave that the OS refuses (a folder for a file, no permission, ...)
        paths = " -> ".join(f"'{p}'" for p in (exc.filename, exc.filename2) if p is not None)
        print(f"niasa: error: {paths + ': ' if paths else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("niasa: interrupted", file=sys.stderr)
        return 130


