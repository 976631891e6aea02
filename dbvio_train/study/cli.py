"""``dbvio-study --preset car|mav --out DIR [--seeds 3] [--rows ...] [--budget study|reduced|N,M]``.

Trains and evaluates every row of the preset with the same data, steps and schedule, on its
held-out sequences, and writes ``DIR/study.json``, ``DIR/study.md`` and ``DIR/plots``.  Rerun the
same command to resume: finished runs are read back (see :mod:`dbvio_train.study.runner`).
"""

from __future__ import annotations

import argparse
import sys

from dbvio_train.errors import DBVIO_ERRORS

from .presets import BUDGETS, PRESETS, get_preset, parse_budget
from .rows import ROWS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dbvio-study", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", required=True, choices=sorted(PRESETS))
    p.add_argument("--out", required=True, help="study folder (resumed when it exists)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per learned row (default 3)")
    p.add_argument("--rows", nargs="+", default=None, metavar="KEY", help=f"rows to run (default all): {sorted(ROWS)}")
    p.add_argument("--budget", default="study",
                   help=f"steps per front-end and per row: one of {sorted(BUDGETS)} or FRONTEND_STEPS,ROW_STEPS "
                        "(default study; a resumed folder must use the same)")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: write the report from the runs DIR has finished (rows with none left out)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    from .runner import run_study

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        doc = run_study(get_preset(args.preset), args.out, seeds=args.seeds, rows=args.rows,
                        budget=parse_budget(args.budget), progress=not args.quiet, argv=argv,
                        report_only=args.report_only)
    except DBVIO_ERRORS as e:
        print(f"dbvio-study: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"study: {args.out}/study.json, {args.out}/study.md ({len(doc['rows'])} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
