"""Study presets: where a preset's data comes from, its training config, and the budget of steps.

A preset is a demo plan (:class:`dbvio_train.demo.DemoPlan`: which synthetic sequences are
trained on and held out, their size and the metric's segment lengths) plus the training config
whose first stage trains the front-end and whose second stage (frozen front-end) trains a
row's decoder.  ``car`` is the demo's own plan, so the study's held-out sequences are the
demo's; ``mav`` plugs in the same way once the demo has a MAV plan (:func:`_mav_plan`);
``tiny`` is the CI-sized plan the tests run.

Budget: one for every row of a study, in optimiser steps (equal steps matter more than long
ones): ``frontend_steps`` for stage 1, ``row_steps`` for each row's decoder stage, spread over
the config's epochs so its LR milestones (in epochs) keep their place.  The ``study`` budget is
the one sized to fit a whole preset (3 seeds) in about 3 hours of the 2-core development VM
(``docs/study/README.md`` has the arithmetic).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from dbvio_runtime.errors import InputError

REPO_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


class StudyConfigError(InputError):
    """An unknown preset / budget, or a preset whose data this checkout cannot make."""


@dataclass(frozen=True)
class Budget:
    """Optimiser steps of stage 1 (one shared front-end) and of each row's decoder stage."""

    name: str
    frontend_steps: int
    row_steps: int

    def __post_init__(self) -> None:
        if self.frontend_steps < 1 or self.row_steps < 1:
            raise StudyConfigError(f"budget {self.name!r}: steps must be >= 1, got {self.frontend_steps}, "
                                   f"{self.row_steps}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: named budgets.  ``study``: the 3-hour one (docs/study/README.md); ``reduced``: a quarter of it,
#: for a first look; ``tiny``: the tests'
BUDGETS: dict[str, Budget] = {
    "study": Budget("study", frontend_steps=1200, row_steps=600),
    "reduced": Budget("reduced", frontend_steps=300, row_steps=150),
    "tiny": Budget("tiny", frontend_steps=2, row_steps=2),
}


def parse_budget(text: str) -> Budget:
    """A budget name (``study``, ``reduced``, ``tiny``) or ``FRONTEND_STEPS,ROW_STEPS``."""
    if text in BUDGETS:
        return BUDGETS[text]
    try:
        a, b = (int(x) for x in text.split(","))
    except ValueError:
        raise StudyConfigError(f"--budget must be one of {sorted(BUDGETS)} or FRONTEND_STEPS,ROW_STEPS, "
                               f"got {text!r}") from None
    return Budget(f"{a},{b}", a, b)


@dataclass(frozen=True)
class StudyPreset:
    """One preset: its rows, data plan, training config and the table it reproduces."""

    name: str
    #: the demo plan the sequences come from (``None``: built lazily by ``plan_factory``)
    plan_factory: Callable[[], Any]
    #: the training config (in configs/); None: the demo plan's own
    config: str | None
    #: rows in the order of the paper's ablation table of this preset (then the extra rows)
    rows: tuple[str, ...]
    paper_table: tuple[str, ...]
    #: the stereo baseline of the ``full_depth_stereo`` row's rig (KITTI's 0.54 m; EuRoC's 0.11 m)
    stereo_baseline_m: float = 0.54
    description: str = ""

    def plan(self) -> Any:
        return self.plan_factory()

    @property
    def config_name(self) -> str:
        return self.config or self.plan().config

    def train_config(self):
        from dbvio_train.train.config import load_config

        return load_config(REPO_CONFIGS / self.config_name)

    def stages(self, budget: Budget, max_steps_per_epoch: int | None = None) -> tuple[Any, Any]:
        """``(stage 1, row stage)`` of the config with the budget's steps spread over their epochs
        (more epochs where one pass over the data, ``max_steps_per_epoch`` batches, cannot hold them).

        The row stage is the config's first frozen-front-end stage with the AGE input on: every row
        trains its whole decoder in that one stage (the MAV config's separate no-AGE / AGE stages
        become one, so every row gets the same steps and schedule).
        """
        cfg = self.train_config()
        if len(cfg.stages) < 2:
            raise StudyConfigError(f"{self.config_name}: the study needs a front-end stage and a frozen-front-end "
                                   "stage")
        s1, s2 = cfg.stages[0], cfg.stages[1]
        if s1.freeze_frontend or not s2.freeze_frontend:
            raise StudyConfigError(f"{self.config_name}: stage 1 must train the front-end and stage 2 freeze it")
        return (spread(s1, budget.frontend_steps, max_steps_per_epoch),
                dataclasses.replace(spread(s2, budget.row_steps, max_steps_per_epoch), use_age=True))


def stage_dict(stage) -> dict[str, Any]:
    """A stage's schedule as ``study.json`` and each run record it."""
    return {"name": stage.name, "epochs": stage.epochs, "steps_per_epoch": stage.steps_per_epoch,
            "lr_schedule": [list(x) for x in stage.lr_schedule], "lambda1": stage.lambda1, "lambda2": stage.lambda2,
            "alpha": stage.alpha}


def spread(stage, steps: int, max_steps_per_epoch: int | None = None):
    """``stage`` running ``steps`` optimiser steps: as many per epoch as fit its epochs (>= 1 each).

    An epoch is at most one pass over the training windows (``max_steps_per_epoch`` batches), so a
    budget that its epochs cannot hold gets more epochs instead of being capped, with the LR
    milestones stretched by the same factor: the schedule keeps its shape and the row runs the steps
    the budget names.
    """
    epochs = min(stage.epochs, steps)
    kept = tuple((e, lr) for e, lr in stage.lr_schedule if e < epochs)
    per_epoch = max(1, math.ceil(steps / epochs))
    if max_steps_per_epoch is not None and per_epoch > max_steps_per_epoch:
        if max_steps_per_epoch < 1:
            raise StudyConfigError(f"stage {stage.name!r}: an epoch must hold >= 1 batch, got {max_steps_per_epoch}")
        longer = math.ceil(steps / max_steps_per_epoch)
        kept = tuple((round(e * longer / epochs), lr) for e, lr in kept)  # strictly increasing: longer > epochs
        epochs, per_epoch = longer, math.ceil(steps / longer)
    return dataclasses.replace(stage, epochs=epochs, steps_per_epoch=per_epoch, lr_schedule=kept)


def _demo_plan(name: str) -> Callable[[], Any]:
    def make():
        from dbvio_train import demo

        if name == "tiny":  # the quick plan without the replayed KITTI drive (no ../shared/data needed)
            return dataclasses.replace(demo.QUICK, train_replay=0, train_seconds=3.0, test_seconds=6.0)
        return {"full": demo.FULL, "quick": demo.QUICK, "mav_quick": demo.PLANS[("mav", True)]}[name]
    return make


def _mav_plan() -> Any:
    """The demo's MAV plan (``dbvio-demo --preset mav``: generated flights + replayed EuRoC V1_02)."""
    from dbvio_train import demo

    plan = getattr(demo, "PLANS", {}).get(("mav", False))
    if plan is None:
        raise StudyConfigError("preset 'mav' needs the demo's MAV plan (demo.PLANS[('mav', False)], dbvio-demo "
                               "--preset mav), which this checkout does not have")
    return plan


CAR_ROWS = ("none", "dgf", "db_dgf", "dgf_age", "full")
MAV_ROWS = ("none", "db", "db_age", "age", "full")
EXTRA_ROWS = ("full_prior", "none_prior", "full_window_age", "full_age_warm",
              "full_age_warm_no_phi", "full_depth_gt", "full_depth_mono",
              "full_depth_stereo", "full_prior_depth_mono", "full_prior_depth_stereo", "vsvio",
              "open3d_rgbd", "rgbd_pnp", "gtsam_vio", "imu_dead_reckoning")

PRESETS: dict[str, StudyPreset] = {
    "car": StudyPreset("car", _demo_plan("full"), None, CAR_ROWS + EXTRA_ROWS, CAR_ROWS,
                       description="the demo's car world: synthetic drives + replayed KITTI 00 motion, 10 Hz"),
    "mav": StudyPreset("mav", _mav_plan, None, MAV_ROWS + EXTRA_ROWS, MAV_ROWS, stereo_baseline_m=0.11,
                       description="the demo's MAV world (dbvio-demo --preset mav): flights + EuRoC V1_02 replay"),
    "tiny": StudyPreset("tiny", _demo_plan("tiny"), None, CAR_ROWS + EXTRA_ROWS, CAR_ROWS,
                        description="the CI-sized demo plan, synthetic drives only (tests)"),
    "mav_tiny": StudyPreset("mav_tiny", _demo_plan("mav_quick"), None, MAV_ROWS + EXTRA_ROWS, MAV_ROWS,
                            stereo_baseline_m=0.11, description="the CI-sized MAV demo plan (tests)"),
}


def get_preset(name: str) -> StudyPreset:
    if name not in PRESETS:
        raise StudyConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
