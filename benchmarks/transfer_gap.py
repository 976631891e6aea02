"""The per-step transfer gap of a finished demo folder, from its recorded trajectories (no re-run).

    python benchmarks/transfer_gap.py DEMO_DIR [DEMO_DIR ...] [--json OUT]

For demos recorded before ``results.json`` carried ``ood.per_step_gap``: reads each OOD sequence's
ground truth, the in-distribution run and the OOD run of the same trajectory (``trajectories/``, KITTI
format) and prints :func:`dbvio_train.eval.paired.per_step_transfer_gap` beside the recorded t_rel gap.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def demo_gap(demo: Path) -> dict[str, Any]:
    from dbvio_runtime.trajectory_io import read_kitti
    from dbvio_train.eval.paired import per_step_transfer_gap

    res = json.loads((demo / "results.json").read_text())
    ood = res.get("ood")
    if not ood:
        raise SystemExit(f"{demo}: results.json has no OOD section")
    traj = demo / "trajectories"
    gt, a, b = {}, {}, {}
    for base, name in ood["sequences"].items():
        gt[base] = read_kitti(traj / "ground_truth" / f"{base}.kitti.txt").T_world_cam
        a[base] = read_kitti(traj / "dbvio_fp32" / f"{base}.kitti.txt").T_world_cam
        b[base] = read_kitti(traj / "dbvio_fp32_ood" / f"{name}.kitti.txt").T_world_cam
    step = {k: v.to_dict() for k, v in per_step_transfer_gap(gt, a, b).items()}
    return {"demo": str(demo), "commit": res.get("commit"), "preset": res.get("preset"),
            "world": res.get("world", {}).get("name"), "sequences": ood["sequences"],
            "t_rel_gap_pct": ood["transfer_gap"]["t_rel_pct"],
            "t_rel_in_distribution_pct": ood["dbvio_fp32_in_distribution"]["t_rel_pct"],
            "t_rel_ood_pct": ood["dbvio_fp32"]["t_rel_pct"], "per_step_gap": step}


def main(argv: list[str] | None = None) -> int:
    from dbvio_train.eval.paired import gap_text

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demos", nargs="+", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = [demo_gap(d) for d in args.demos]
    for r in rows:
        t = r["per_step_gap"]["trans_cm"]
        print(f"{r['demo']} ({r['preset']}, {r['commit'][:7] if r['commit'] else '?'}): t_rel gap "
              f"{r['t_rel_gap_pct']:+.2f} points; per-step translation {t['mean_a']:.2f} -> {t['mean_b']:.2f} cm, "
              f"gap {gap_text(t, unit='cm')}, blocks {t['block_steps']}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
