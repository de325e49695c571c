"""``niasa log --out FILE.mcap``: simulate stage moves and write them as an MCAP stage log.

The simulation is ``niasa_jax.logsim.simulate_log(n_moves, seed, **options)``, which returns NumPy
arrays ``t`` [s], ``position`` [m], ``force`` [N], ``command`` [m] and ``metadata`` (MCAP metadata
records, e.g. ``"stage"`` and the true parameters as ``"truth"``). It is imported only when the
command runs. Options left unset are not passed, so the simulator's own defaults apply.
"""

from __future__ import annotations

import argparse

# simulate_log keyword -> (CLI flag, type, help); passed only when given on the command line
_SIM_OPTIONS = {
    "sigma": ("--sigma", float, "Dahl pre-sliding stiffness sigma [N/m]"),
    "f_c": ("--f-c", float, "Coulomb friction level F_C [N]"),
    "shape": ("--shape", float, "Dahl shape exponent i (friction dahl_shape)"),
    "mass": ("--mass", float, "moving mass [kg]"),
    "viscous": ("--viscous", float, "viscous friction [N s/m]"),
    "friction": ("--friction", str, "friction model: dahl, dahl_shape, maxwell_slip or none"),
    "controller": ("--controller", str, "controller: niasa or pid"),
    "distance": ("--distance", float, "largest move distance [m]"),
    "min_distance": ("--min-distance", float, "smallest move distance [m]"),
    "duration": ("--duration", float, "move duration [s]"),
    "dwell_s": ("--dwell", float, "dwell after each move [s]"),
    "servo_rate": ("--servo-rate", float, "servo (sample) rate [Hz]"),
    "substeps": ("--substeps", int, "plant integration substeps per servo period"),
    "encoder_resolution": ("--encoder-resolution", float, "encoder resolution [m]"),
    "force_noise_std": ("--force-noise", float, "force measurement noise, standard deviation [N]"),
    "force_offset": ("--force-offset", float, "constant offset of the logged force [N]"),
    "travel": ("--travel", float, "stage travel [m]"),
    "mass_error": ("--mass-error", float, "relative error of the feed-forward mass"),
    "profile": ("--profile", str, "motion profile (e.g. cycloidal)"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``niasa log``."""
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="output MCAP stage log")
    parser.add_argument("--moves", type=int, default=20, help="number of moves to simulate (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    for dest, (flag, typ, help_) in _SIM_OPTIONS.items():
        parser.add_argument(flag, dest=dest, type=typ, default=None, help=help_ + " (default: the simulator's)")
    parser.add_argument("--encoding", choices=("ros2", "protobuf", "json"), default="ros2", help="message encoding (default %(default)s)")
    parser.add_argument("--joint", default=None, metavar="NAME", help="the joint's name in every message (default: the metadata's stage.joint, else x)")


def run(args: argparse.Namespace) -> int:
    """Simulate and write; print one line with what was written."""
    from identification.mcap import write_log
    from niasa_jax.errors import NiasaError

    if args.moves < 1:
        raise NiasaError(f"--moves must be >= 1 (got {args.moves})")
    try:
        from niasa_jax.studies.logsim import simulate_log
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("niasa_jax.studies.logsim"):
            raise NiasaError("the log simulator (niasa_jax.logsim.simulate_log) is not available in this build") from exc
        raise
    options = {k: getattr(args, k) for k in _SIM_OPTIONS if getattr(args, k) is not None}
    sim = simulate_log(args.moves, args.seed, **options)
    metadata = {str(k): {str(a): str(b) for a, b in v.items()} for k, v in (sim.get("metadata") or {}).items()}
    write_log(args.out, sim["t"], sim["position"], sim["force"], sim.get("command"), metadata=metadata, encoding=args.encoding, joint=args.joint)
    n = len(sim["t"])
    print(f"wrote {args.out}: {n} samples, {float(sim['t'][-1]) - float(sim['t'][0]):.3f} s, {args.moves} moves (seed {args.seed})")
    return 0
