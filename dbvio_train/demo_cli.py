"""``dbvio-demo``: the command line of the end-to-end demo (:mod:`dbvio_train.demo`) and its peer rows.

Why a module of its own: the demo's peer rows (:mod:`dbvio_train.demo_peers`) and the study's
presets build on the demo's plans and helpers; the command that runs both sits above all three,
so no module imports back into one that imports it.
"""

from __future__ import annotations

import argparse
import sys

from dbvio_train import demo
from dbvio_train.demo_peers import run_peers
from dbvio_train.demo_world import WIDE_COMPONENTS, WORLDS


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="dbvio-demo", description=demo.__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder (data, model, trajectories, plots, report)")
    ap.add_argument("--quick", action="store_true", help="the CI-sized run (tiny data and model, a few steps)")
    ap.add_argument("--preset", choices=("car", "mav"), default="car",
                    help="car: KITTI-like drives (default); mav: EuRoC-like flights, the paper's three EuRoC stages")
    ap.add_argument("--world", choices=WORLDS, default="default",
                    help="default: the first demo's world; wide: randomised appearance, sensor and imaging chain, "
                         "stops, the platform's IMU unit, monocular-like depth, plus an out-of-distribution "
                         "held-out set (transfer gap in the report); mixed: wide, but every second training "
                         "sequence with the default world's images")
    ap.add_argument("--wide-without", nargs="+", default=[], metavar="COMPONENT", choices=WIDE_COMPONENTS,
                    help="with --world wide or mixed: leave these components as in the default world "
                         f"({', '.join(WIDE_COMPONENTS)}), to find which one a failure of the wide world comes from")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quiet", action="store_true", help="no progress bars / table on stdout")
    ap.add_argument("--budget-s", type=float, default=-1.0,
                    help="wall-clock budget of the whole demo in s (default: the plan's, 900 for the full demo; "
                         "0 = none, train every configured step)")
    ap.add_argument("--depth-source", choices=demo.DEPTH_SOURCES, default=None,
                    help="DGF depth: stereo (SGBM on a rendered right camera, 0.54 m baseline; training and the "
                         "runtime both use it) or rendered (exact); default: "
                         + ", ".join(f"{k} {v}" for k, v in demo.DEFAULT_DEPTH_SOURCE.items())
                         + " (the wide worlds: monocular-like)")
    ap.add_argument("--peers", action="store_true",
                    help="afterwards, add the VS-VIO and Open3D RGB-D rows on the same held-out sequences "
                         "(dbvio_train.demo_peers; Open3D needs the study extra)")
    ap.add_argument("--init-frontend", default=None, metavar="CKPT_OR_DEMO_DIR",
                    help="start stage 1 from this checkpoint's trained front-end (or an earlier demo folder's "
                         "train/checkpoints/stage_frontend.pt): e.g. --world wide from a default-world demo, the "
                         "curriculum that makes the wide world train")
    args = ap.parse_args(argv)
    budget = None if args.budget_s == 0 else args.budget_s
    demo.run_demo(args.out, quick=args.quick, seed=args.seed, progress=not args.quiet, argv=argv, budget_s=budget,
                  depth_source=args.depth_source, preset=args.preset, world=args.world,
                  wide_without=tuple(args.wide_without), init_frontend=args.init_frontend)
    if args.peers:
        run_peers(args.out, quick=args.quick, seed=args.seed, preset=args.preset, progress=not args.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
