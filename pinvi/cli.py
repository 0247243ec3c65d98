"""The `pinvi` command.

    pinvi fit [PROBLEM] [options]     fit PROBLEM with its tested recipe (`pinvi.solve`); write the results
    pinvi problems                    the problems: dimension, what they are, their recipe
    pinvi show MODEL                  the model's samples on the robot, in the browser (or --image PNG)
    pinvi ik MODEL --y Y1 Y2 Y3       answer IK queries from a saved model (samples of q, polished by IK)
    pinvi robots                      the built-in robots
    pinvi --version

Each sub-command lives in `pinvi.commands` (a module with `add_parsers(sub, with_help)` and `run(args)`).
Output folder of `pinvi fit` (default pinvi-out/PROBLEM): model.npz (the mixture, see the README), metrics.json
(the figures, the recipe as run, how the fit ended), history.csv (one row per step), figure.png (unconditional
problems) and checkpoint.npz (`--resume` continues from it). Exit codes: 0 done (also when a time budget ends the
fit), 2 bad arguments or files, 3 the fit stopped on a non-finite number (results still written), 130
interrupted (rerun with --resume).
"""

import argparse
import os
import sys

# One BLAS thread: the arrays of a fit are many small batched products, which extra threads only slow down on a
# small shared machine (a Talos fit under load took minutes with the default threads, 55 s with one). Set before
# NumPy is imported; the environment wins if it says otherwise.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pinvi.commands import COMMANDS  # noqa: E402
from pinvi.commands.common import UsageError  # noqa: E402


def parser(with_help=None):
    """The argument parser; `with_help`: the sub-command whose --help is asked for (it may list more)."""
    from pinvi import __version__
    ap = argparse.ArgumentParser(prog="pinvi", description="Distributions of robot configurations by variational "
                                 "inference with mixture models, on Pinocchio.")
    ap.add_argument("--version", action="version", version=f"pinvi {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for name, module in COMMANDS.items():
        module.add_parsers(sub, with_help=with_help == name)
    return ap


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        asked = next((a for a in argv if not a.startswith("-")), None) if ("-h" in argv or "--help" in argv) \
            else None
        args = parser(with_help=asked).parse_args(argv)
        return COMMANDS.run(args)
    except UsageError as exc:
        print(f"pinvi: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pinvi: interrupted (rerun with --resume to continue from the last checkpoint)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
