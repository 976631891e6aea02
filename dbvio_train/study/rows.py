"""The study's rows: what each ``study.json`` key trains (or runs) and on which depth.

A learned row is the preset's model with switches set (DB, DGF, AGE, the AGE rotation prior)
and a depth source for the DGF input (``rendered``: the renderer's exact depth; ``mono``:
:data:`MONO_DEPTH`, monocular-like; ``stereo``: the runtime's SGBM stereo depth on a rendered
right camera).  Rows with the same front-end (DGF on or off, the same depth source) share its
stage-1 training: the paper's later stages freeze it, so only the decoder differs.  Every row
starts its decoder fresh on that frozen front-end and trains it for the same steps.

Every learned row turns the AGE rotation prior off unless its key says ``_prior`` (the paper's
network has none; ``ModelConfig.age_rotation_prior``), and the uncertainty heads off (they read
detached features, so the poses do not depend on them; they would only cost time).

``vsvio`` is the VS-VIO peer (:meth:`ModelConfig.vsvio`): its own front-end, trained end to end
for stage 1's plus a row's steps in one stage, as VS-VIO trains (no frozen stage).
Classical rows run the peers of :mod:`dbvio_train.peers` through its registry, IMU dead reckoning
among them, tuned on training sequences only (``runner.ClassicalPeer``; skipped, with the reason,
where their extra is not installed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dbvio_train.data.synthetic.depth_degrade import DepthDegradation

#: the ``full_depth_mono`` row's depth: what a monocular metric-depth network gives -- an unknown
#: per-sequence scale within +-25 %, 10 % log-normal per-pixel noise, 5 % of the pixels as blob holes,
#: nothing beyond 80 m
MONO_DEPTH = DepthDegradation(relative_scale_range=(0.8, 1.25), noise_sigma=0.10, hole_fraction=0.05,
                              hole_blob_px=2.0, max_range_m=80.0)
DEPTH_SOURCES = ("rendered", "mono", "stereo")
#: what every row is scored on, per held-out sequence (the runner records them, the report tables them)
METRICS = ("t_rel_pct", "r_rel_deg_per_km", "ate_rmse_m", "ate_se3_rmse_m")

_OFF = {"use_db": False, "use_dgf": False, "use_age": False}


@dataclass(frozen=True)
class Row:
    """One row of the study (a ``study.json`` key)."""

    key: str
    label: str
    kind: str  # "learned" | "vsvio" | "peer"
    #: ModelConfig overrides on the preset's model (learned rows)
    model: dict[str, Any] = field(default_factory=dict)
    depth: str = "rendered"
    #: the row that has the very same training and inputs (its runs are this row's too)
    same_as: str | None = None
    #: the classical peer's name in dbvio_train.peers.registry (kind "peer")
    peer: str | None = None
    #: the AGE encoder at the row stage's start (``StageConfig.age_init``): ``"keep"`` fresh, as the paper's
    #: rows; ``"from_raw"`` a copy of the frozen stage-1 raw inertial encoder (attitude inputs at zero weight)
    age_init: str = "keep"
    #: False: the row stage feeds zeros for the AGE attitude (``StageConfig.use_age = False``).  With
    #: ``age_init = "from_raw"`` the attitude weights then get no gradient and stay exactly zero, so the
    #: evaluation's real attitude reaches nothing: the row is the trainable warm AGE encoder without attitude
    attitude_input: bool = True

    @property
    def switches(self) -> tuple[bool, bool, bool]:
        """(DB, DGF, AGE), the paper's ablation columns."""
        m = {**_OFF, **self.model}
        return bool(m["use_db"]), bool(m["use_dgf"]), bool(m["use_age"])

    @property
    def frontend(self) -> str | None:
        """The key of the stage-1 front-end this row shares (None: it trains its own / is classical)."""
        if self.kind != "learned":
            return None
        return f"dgf_{self.depth}" if self.switches[1] else "rgb"

    def model_overrides(self) -> dict[str, Any]:
        """The full set of overrides: switches, the prior off unless set, no uncertainty heads."""
        return {**_OFF, "age_rotation_prior": False, "predict_uncertainty": False, **self.model}


def _learned(key: str, label: str, db: bool, dgf: bool, age: bool, prior: bool = False, depth: str = "rendered",
             **kw: Any) -> Row:
    model = {"use_db": db, "use_dgf": dgf, "use_age": age, "age_rotation_prior": prior}
    if prior and not age:
        model["rotation_prior_without_age"] = True
    return Row(key, label, "learned", model, depth, **kw)


ROWS: dict[str, Row] = {r.key: r for r in (
    _learned("none", "w/o DB, DGF, AGE", False, False, False),
    _learned("dgf", "DGF", False, True, False),
    _learned("db", "DB", True, False, False),
    _learned("db_dgf", "DB + DGF", True, True, False),
    _learned("dgf_age", "DGF + AGE", False, True, True),
    _learned("db_age", "DB + AGE", True, False, True),
    _learned("age", "AGE", False, False, True),
    _learned("full", "DB-VIO (DB + DGF + AGE)", True, True, True),
    _learned("full_prior", "DB-VIO + AGE rotation prior", True, True, True, prior=True),
    _learned("none_prior", "w/o DB, DGF, AGE + AGE rotation prior", False, False, False, prior=True),
    # diagnostic (not a paper row): the AGE encoder reads each window's attitude relative to its first sample,
    # not the attitude carried from the sequence start (ModelConfig.age_frame), on the same front-end as `full`
    Row("full_window_age", "DB-VIO, AGE attitude relative to each window", "learned",
        {"use_db": True, "use_dgf": True, "use_age": True, "age_rotation_prior": False, "age_frame": "window"}),
    # diagnostic (not a paper row): the AGE encoder starts as the trained stage-1 raw inertial encoder (its attitude
    # inputs at zero weight) instead of from scratch, so it is not handicapped against the no-AGE rows
    _learned("full_age_warm", "DB-VIO, AGE encoder warm-started from the raw one", True, True, True,
             age_init="from_raw"),
    # diagnostic: as full_age_warm, trained with the attitude zeroed (so it never reaches the encoder): tells the
    # attitude input apart from a trainable inertial encoder in the rotation branch
    _learned("full_age_warm_no_phi", "DB-VIO, warm AGE encoder trained without the attitude", True, True, True,
             age_init="from_raw", attitude_input=False),
    _learned("full_depth_gt", "DB-VIO, rendered depth", True, True, True, same_as="full"),
    _learned("full_depth_mono", "DB-VIO, monocular-like depth", True, True, True, depth="mono"),
    _learned("full_depth_stereo", "DB-VIO, stereo depth", True, True, True, depth="stereo"),
    # depth realism on the best learned row (beyond the paper): the rotation prior on, the same depth sources
    _learned("full_prior_depth_mono", "DB-VIO + AGE prior, monocular-like depth", True, True, True, prior=True,
             depth="mono"),
    _learned("full_prior_depth_stereo", "DB-VIO + AGE prior, stereo depth", True, True, True, prior=True,
             depth="stereo"),
    Row("vsvio", "VS-VIO (concat, one LSTM)", "vsvio"),
    Row("open3d_rgbd", "Open3D RGB-D odometry (hybrid)", "peer", depth="rendered", peer="open3d_rgbd"),
    Row("rgbd_pnp", "RGB-D features + PnP (OpenCV)", "peer", depth="rendered", peer="rgbd_pnp"),
    Row("gtsam_vio", "GTSAM VIO (IMU preintegration + RGB-D odometry)", "peer", depth="rendered", peer="gtsam_vio"),
    Row("imu_dead_reckoning", "IMU dead reckoning", "peer", peer="imu_dead_reckoning"),
)}


def rows_for(preset_rows: tuple[str, ...], wanted: list[str] | None = None) -> list[Row]:
    """The rows to run: ``wanted`` (in the preset's order, each known and in the preset) or all of them."""
    from .presets import StudyConfigError

    if wanted:
        unknown = [k for k in wanted if k not in preset_rows]
        if unknown:
            raise StudyConfigError(f"rows {unknown} are not rows of this preset; its rows: {list(preset_rows)}")
        keys = [k for k in preset_rows if k in wanted]
    else:
        keys = list(preset_rows)
    return [ROWS[k] for k in keys]
