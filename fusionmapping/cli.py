"""``fusionmapping`` command line: one subcommand per verb, each in the module that owns it.

Subcommand modules expose ``main(argv: list[str], prog: str) -> int`` and build their options from a typed
config with tyro. This dispatcher imports only the module that is asked for (so ``info`` does not
pay for torch) and turns :class:`~fusionmapping.errors.FusionMappingError` into one clear line on
stderr with a non-zero exit code.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Callable

# torch's OpenMP threads busy-wait by default, which on a small or shared CPU makes several
# threads slower than one. Must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .errors import FusionMappingError

COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("fusionmapping.commands", "Describe a sequence (layout, frames, calibration) as JSON."),
    "synth": ("fusionmapping.data.synth_cli", "Generate a synthetic sequence in KITTI odometry layout."),
    "odometry": ("fusionmapping.odometry.cli", "Run kiss-icp LiDAR odometry over a sequence (cached)."),
    "bench": ("fusionmapping.evaluation.bench", "Per-stage timings, printed as a table (or --json)."),
    "bench-data": ("fusionmapping.train.bench_data", "The training data path against the model: samples/s, step time."),
    "pack": ("fusionmapping.train.pack_write", "Pack a training source at one network resolution (a sample store)."),
    "train-depth": ("fusionmapping.train.depth", "Train the depth network F_est (self-supervised)."),
    "train-refine": ("fusionmapping.train.refine", "Train the refinement network F_refine."),
    "eval": ("fusionmapping.evaluation.evaluate", "Evaluate variants: the ablation table (paper Table I)."),
    "figures": ("fusionmapping.evaluation.figures_cli", "Write the paper's kinds of figures as PNG and PDF."),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: fusionmapping <command> [options]   (fusionmapping <command> --help)", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def run_subcommand(module_name: str, argv: list[str], prog: str) -> int:
    """Import ``module_name`` and run its ``main(argv)`` (:func:`run_main`)."""
    return run_main(lambda: importlib.import_module(module_name).main(argv, prog=prog))


def run_main(main: Callable[[], int | None]) -> int:
    """Run ``main()``, mapping our errors to one line on stderr and exit code 2 (the subcommands
    and the scripts in ``scripts/``)."""
    try:
        return int(main() or 0)
    except FusionMappingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader closed the pipe (``... | head``): end quietly, as cat does; stdout goes to
        # /dev/null so the interpreter's last flush cannot raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 1
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return run_subcommand(COMMANDS[name][0], rest, prog=f"fusionmapping {name}")


if __name__ == "__main__":
    sys.exit(main())
