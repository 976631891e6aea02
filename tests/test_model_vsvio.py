"""The VS-VIO peer (``ModelConfig.vsvio``), the rotation prior without AGE, and ``init_frontend``.

VS-VIO is this network with DB, DGF, AGE, CMF and the VFM convolutions off, so it trains with the
same loop and exports through the same graphs; the tests check its shape, that it trains, that
its export runs in the runtime as torch does, and the two study hooks (``rotation_prior_without_age``
and the shared front-end, ``TrainConfig.init_frontend``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dbvio_runtime import Manifest, Odometer, OdometerOptions
from dbvio_train.model import DBVIO, ModelConfig
from dbvio_train.model.cmf import ConcatFusion, CrossModalFusion
from dbvio_train.model.decoder import Branch
from runtime_streams import R_BC, TINY_CONFIG, exported_tiny, make_stream, run_odometer, torch_reference_poses
from runtime_streams import torch_threads

VSVIO_TINY = dict(use_db=False, use_dgf=False, use_age=False, age_rotation_prior=False, fusion="concat",
                  visual_head="linear")


def test_vsvio_config_is_ours_with_the_additions_off():
    cfg = ModelConfig.vsvio()
    small = ModelConfig.small()
    assert (cfg.use_db, cfg.use_dgf, cfg.use_age, cfg.rotation_prior) == (False, False, False, False)
    assert (cfg.fusion, cfg.visual_head, cfg.predict_uncertainty) == ("concat", "linear", False)
    # sizes scaled like the small config: the same widths as our model
    for k in ("height", "width", "width_mult", "visual_dim", "imu_dim", "hidden_size", "lstm_layers"):
        assert getattr(cfg, k) == getattr(small, k), k
    paper = ModelConfig.vsvio(ModelConfig.paper())
    assert (paper.visual_dim, paper.imu_dim, paper.hidden_size, paper.lstm_layers) == (512, 256, 1024, 2)
    b = Branch(6, paper.visual_dim, paper.imu_dim, paper.cmf_dim, paper.cmf_heads, paper.hidden_size,
               paper.lstm_layers, fusion=paper.fusion)
    assert isinstance(b.cmf, ConcatFusion) and b.cell.input_size == 512 + 256  # VS-VIO's LSTM input
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    # from a config with dbvio's photometric normalisation on (the car demo's), the peer stays as published
    ours = ModelConfig.vsvio(ModelConfig.small().replace(rgb_gain_match=True))
    assert (ours.rgb_gain_match, ours.rgb_frame_norm) == (False, False)
    with pytest.raises(Exception, match="fusion"):
        ModelConfig(fusion="gated")
    with pytest.raises(Exception, match="use_dgf=False"):
        ModelConfig(visual_head="linear", use_dgf=True)


def test_vsvio_forward_shapes_and_modules():
    torch.manual_seed(0)
    model = DBVIO(ModelConfig(**{**TINY_CONFIG, **VSVIO_TINY}))
    assert model.depth_encoder is None and model.inertial_age is None and model.branch_rot is None
    assert isinstance(model.branch_single.cmf, ConcatFusion)
    assert isinstance(model.visual_fusion.fuse, torch.nn.Identity)
    assert not any(isinstance(m, CrossModalFusion) for m in model.modules())
    b, L, k1 = 3, 4, TINY_CONFIG["imu_samples"]
    rgb = torch.randn(b, L, 3, 32, 64)
    imu = torch.randn(b, L - 1, k1, 6)
    poses, state = model(rgb, None, imu, None)
    assert poses.shape == (b, L - 1, 6) and len(state) == 2
    assert state[0].shape == (TINY_CONFIG["lstm_layers"], b, TINY_CONFIG["hidden_size"])
    ours = DBVIO(ModelConfig(**{**TINY_CONFIG, "use_db": False, "use_dgf": False, "use_age": False}))
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(model) < n(ours)  # no CMF, no VFM convolutions


def test_vsvio_trains_with_our_loop(tmp_path):
    from dbvio_train.train.config import TrainConfig
    from dbvio_train.train.loop import train

    raw = {
        "data": {"kind": "synthetic", "synthetic_seconds": 1.5, "synthetic_height": 32, "synthetic_width": 64,
                 "synthetic_num_train": 1, "synthetic_num_test": 0, "stride": 2},
        "model": {"preset": "small", **{k: v for k, v in TINY_CONFIG.items()}, **VSVIO_TINY},
        "batch_size": 2, "seq_len": 4, "seed": 1, "amp": "fp32",
        "stages": [{"name": "all", "decoder": "single", "epochs": 1, "steps_per_epoch": 3,
                    "lr_schedule": [[0, 5e-4]]}],
    }
    cfg = TrainConfig.from_dict(raw)
    torch.manual_seed(1)
    before = {k: v.clone() for k, v in DBVIO(cfg.model_config()).state_dict().items()}
    res = train(cfg, tmp_path, progress=False)
    assert res.finished and len(res.history) == 3 and all(np.isfinite(r["loss"]) for r in res.history)
    after = res.model.state_dict()
    moved = [k for k in after if after[k].dtype.is_floating_point and not torch.equal(after[k], before[k])]
    assert any(k.startswith("rgb_encoder.") for k in moved) and any(k.startswith("branch_single.cell") for k in moved)


def test_vsvio_exports_and_the_runtime_runs_it_as_torch_does(tmp_path_factory):
    model, root = exported_tiny(tmp_path_factory.mktemp("vsvio"), name="vsvio", **VSVIO_TINY)
    m = Manifest.load(root)
    assert [g.name for g in m.graphs] == ["rgb_encoder", "visual_fusion", "inertial_raw", "branch_single"]
    assert m.model_config["fusion"] == "concat" and not m.depth_required
    stream = make_stream(21, seed=2)
    with torch_threads(1):
        res = run_odometer(Odometer.from_dir(root, options=OdometerOptions(threads=1)), stream, np.eye(3),
                           with_depth=False)
        ref = torch_reference_poses(model, stream, np.eye(3), R_BC)
    got = np.array([np.concatenate([r.rotvec, r.trans]) for r in res[1:]])
    assert np.abs(got - ref).max() <= 1e-4


def test_rotation_prior_without_age_encoder(tmp_path_factory):
    """``none_prior``: the single LSTM without AGE, correcting the AGE relative rotation."""
    off = ModelConfig(**{**TINY_CONFIG, "use_db": False, "use_age": False})
    assert not off.rotation_prior and not off.needs_phi  # use_age=False alone: no prior, as before
    on = off.replace(rotation_prior_without_age=True)
    assert on.rotation_prior and on.needs_phi
    torch.manual_seed(0)
    model = DBVIO(on)
    assert model.inertial_age is None and model.branch_single.rotation_residual
    b, L, k1 = 2, 3, on.imu_samples
    phi = torch.randn(b, L - 1, k1, 3) * 0.1
    poses, _ = model.eval()(torch.randn(b, L, 3, 32, 64), torch.rand(b, L, 1, 32, 64), torch.randn(b, L - 1, k1, 6),
                            phi)
    for i in range(L - 1):  # the correction starts at zero: the output is the prior
        torch.testing.assert_close(poses[:, i, :3], model.rotation_prior(phi[:, i]))
    model, root = exported_tiny(tmp_path_factory.mktemp("prior"), name="prior_no_age", use_db=False, use_age=False,
                                rotation_prior_without_age=True)
    m = Manifest.load(root)
    assert "rot_prior" in [i.name for i in m.graph("branch_single").inputs]
    stream = make_stream(21, seed=3)
    with torch_threads(1):
        res = run_odometer(Odometer.from_dir(root, options=OdometerOptions(threads=1)), stream, np.eye(3))
        ref = torch_reference_poses(model, stream, np.eye(3), R_BC)
    got = np.array([np.concatenate([r.rotvec, r.trans]) for r in res[1:]])
    assert np.abs(got - ref).max() <= 1e-4


def test_init_frontend_copies_the_frontend_only(tmp_path):
    from dbvio_train.train.checkpoint import CheckpointError, load_frontend, save_checkpoint

    torch.manual_seed(0)
    src = DBVIO(ModelConfig(**TINY_CONFIG))
    path = save_checkpoint({"model": src.state_dict(), "model_config": src.cfg.to_dict()}, tmp_path / "fe.pt")
    torch.manual_seed(1)
    dst = DBVIO(ModelConfig(**{**TINY_CONFIG, "use_db": False, "age_rotation_prior": False}))
    fresh_branch = {k: v.clone() for k, v in dst.branch_single.state_dict().items()}
    info = load_frontend(dst, path)
    assert set(info["modules"]) == {"rgb_encoder", "depth_encoder", "visual_fusion"}  # raw encoder unused here
    for name in info["modules"]:
        for k, v in getattr(dst, name).state_dict().items():
            assert torch.equal(v, getattr(src, name).state_dict()[k]), (name, k)
    assert all(torch.equal(v, fresh_branch[k]) for k, v in dst.branch_single.state_dict().items())
    other = DBVIO(ModelConfig(**{**TINY_CONFIG, "use_dgf": False, "width_mult": 0.25}))
    with pytest.raises(CheckpointError, match="rgb_encoder"):
        load_frontend(other, path)
