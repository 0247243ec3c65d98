"""`pinvi show MODEL.npz`: the model's samples on the robot in the browser (viser), or a still image."""

import argparse
import sys

from pinvi.commands.common import UsageError, positive_int, seed

NAMES = ("show",)


def add_parsers(sub, with_help=False):
    s = sub.add_parser(
        "show", help="draw a model's samples on the robot in the browser (a 3-D viewer) or as a PNG",
        description="Serve a 3-D view of MODEL.npz (written by `pinvi fit`): the robot's meshes at one sample (a "
        "slider and play go through them), all samples as transparent ghosts (blue: passes every success check; "
        "red: fails one), the experts' targets (target points, support polygon, obstacles) and the sample's "
        "centre of mass; for a conditional model, sliders for the task parameter y draw new samples. The page is "
        "served by this process (viser, its JavaScript included: no internet needed); open the printed address "
        "in a browser and stop with Ctrl-C. --image writes a still image instead, without a browser.",
        epilog="Cost: loading the robot's meshes takes a few seconds (Talos, G1: 5-10 s); a still image of 8 "
               "samples 10-30 s (matplotlib). On a remote machine, forward the port (ssh -L 8080:localhost:8080 "
               "HOST) or serve on --host 0.0.0.0.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("model", help="a model file (.npz) written by `pinvi fit` (its problem is read from it)")
    s.add_argument("--problem", help="the problem (a name, a built-in robot spec or a spec file) when the model file "
                   "does not name it, or to draw it on another")
    s.add_argument("--samples", "-n", type=positive_int("--samples"),
                   help="samples drawn (default 20; a still image draws 8 unless given)")
    s.add_argument("--seed", type=seed, default=0, help="seed of the samples (default 0)")
    s.add_argument("--y", type=float, nargs="+", help="the task parameter of a conditional model (default: the middle "
                   "of its task box)")
    s.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    s.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if it is taken)")
    s.add_argument("--no-ghosts", action="store_true", help="start with the ghosts hidden")
    s.add_argument("--image", metavar="PNG", help="write a still image of the samples (no server, no browser)")
    s.add_argument("--views", nargs="+", default=["front", "side"],
                   choices=["front", "side", "top", "perspective"], help="views of the still image (default front side)")


def run(args):
    from pinvi.distributions import load
    from pinvi.files import FileFormatError
    from pinvi.viewer import Scene, Viewer, problem_for_model, still

    try:
        model = load(args.model)
    except (FileFormatError, FileNotFoundError, OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    try:
        problem = problem_for_model(model, args.problem)
        n = args.samples or (8 if args.image else 20)
        scene = Scene(problem, model, n=n, seed=args.seed, y=args.y)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise UsageError(exc.args[0] if exc.args else str(exc)) from None
    if args.image:
        path = still(problem, model, args.image, n=scene.n, seed=args.seed, y=args.y, views=tuple(args.views))
        print(f"pinvi show: wrote {path} ({scene.n} samples, {int(scene.ok.sum())} pass every check)",
              file=sys.stderr, flush=True)
        return 0
    try:
        viewer = Viewer(scene, host=args.host, port=args.port, ghosts=not args.no_ghosts)
    except OSError as exc:
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {exc}") from None
    print(f"pinvi show: {problem.name}, {scene.n} samples ({int(scene.ok.sum())} pass every check) at {viewer.url} "
          "(Ctrl-C to stop)", file=sys.stderr, flush=True)
    viewer.wait()
    return 0
