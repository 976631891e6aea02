"""DB-VIO network: ablation configs, explicit state, sequence forward == stepping, staged groups."""

from __future__ import annotations

import itertools

import pytest
import torch

from dbvio_runtime.errors import InputError, StateError
from dbvio_train.model import DBVIO, Branch, CrossModalFusion, LSTMStepCell, ModelConfig

TINY = dict(height=32, width=64, width_mult=0.125, visual_dim=32, imu_dim=16, cmf_dim=8, cmf_heads=2,
            hidden_size=16, lstm_layers=2, dropout=0.2)


def tiny(**changes) -> ModelConfig:
    return ModelConfig(**{**TINY, **changes})


def window(cfg: ModelConfig, batch: int = 2, seq: int = 4, dtype=torch.float32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w, k1 = cfg.height, cfg.width, cfg.imu_samples
    rgb = torch.rand(batch, seq, 3, h, w, generator=g, dtype=dtype) - 0.5
    depth = torch.rand(batch, seq, 1, h, w, generator=g, dtype=dtype)
    imu = torch.randn(batch, seq - 1, k1, 6, generator=g, dtype=dtype)
    imu[..., 3:] *= 3.0
    imu[..., 5] += 9.81
    phi = torch.randn(batch, seq - 1, k1, 3, generator=g, dtype=dtype) * 0.3
    return rgb, depth, imu, phi


ABLATIONS = list(itertools.product([True, False], repeat=3))


@pytest.mark.parametrize("use_db,use_dgf,use_age", ABLATIONS)
def test_every_ablation_builds_runs_and_trains(use_db, use_dgf, use_age):
    torch.manual_seed(0)
    cfg = tiny(use_db=use_db, use_dgf=use_dgf, use_age=use_age)
    model = DBVIO(cfg).train()
    assert (model.depth_encoder is not None) == use_dgf
    assert (model.inertial_age is not None) == use_age
    assert (model.branch_rot is not None) == use_db and (model.branch_trans is not None) == use_db
    assert model.branch_single is not None
    rgb, depth, imu, phi = window(cfg)
    poses, state = model(rgb, depth if use_dgf else None, imu, phi if use_age else None)
    assert poses.shape == (2, 3, 6) and torch.isfinite(poses).all()
    assert len(state) == (4 if use_db else 2)
    assert all(s.shape == (cfg.lstm_layers, 2, cfg.hidden_size) for s in state)
    poses.square().sum().backward()

    decoder = "dual" if use_db else "single"
    front = {id(p) for p in model.frontend_parameters()}
    dec = {id(p) for p in model.decoder_parameters(decoder)}
    assert front and dec and not front & dec
    unused = set() if decoder == "single" else {id(p) for p in model.branch_single.parameters()}
    if not use_db and use_age:  # "w/o DB" + AGE: the single branch takes f_i, nothing takes f~_i
        assert model.single_inertial == "age" and not model.uses_raw_inertial
        unused |= {id(p) for p in model.inertial_raw.parameters()}
    assert front | dec | unused == {id(p) for p in model.parameters()}
    # every parameter the decoder uses gets a gradient (nothing dead in the graph)
    for name, p in model.named_parameters():
        if id(p) in front | dec:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    if use_age:
        assert {id(p) for p in model.inertial_age.parameters()} <= dec  # AGE trains with the decoder
    if use_db:  # stage 1 of the paper's schedule: the single LSTM on the raw IMU feature, no AGE needed
        assert model.single_inertial == "raw"
        model.zero_grad()
        single, _ = model(rgb, depth if use_dgf else None, imu, None, decoder="single")
        assert single.shape == (2, 3, 6)
        single.square().sum().backward()
        stage1 = {id(p) for p in model.frontend_parameters()} | {id(p) for p in model.decoder_parameters("single")}
        for name, p in model.named_parameters():
            assert (p.grad is not None) == (id(p) in stage1), name


@pytest.mark.parametrize("decoder", ["dual", "single"])
def test_sequence_forward_is_the_loop_of_steps(decoder):
    torch.manual_seed(1)
    cfg = tiny()
    model = DBVIO(cfg).double().eval()
    rgb, depth, imu, phi = window(cfg, seq=5, dtype=torch.float64)
    poses, state = model(rgb, depth, imu, phi, decoder=decoder)
    manual_state = model.initial_state(2, decoder)
    for i in range(4):
        pose, manual_state = model.step(torch.cat([rgb[:, i], rgb[:, i + 1]], 1),
                                        torch.cat([depth[:, i], depth[:, i + 1]], 1), imu[:, i], phi[:, i],
                                        manual_state, decoder)
        torch.testing.assert_close(pose, poses[:, i], atol=1e-6, rtol=0)
    for a, b in zip(state, manual_state):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    # carrying the state across two windows is the same as one long window (streaming protocol)
    first, mid = model(rgb[:, :3], depth[:, :3], imu[:, :2], phi[:, :2], decoder=decoder)
    second, end = model(rgb[:, 2:], depth[:, 2:], imu[:, 2:], phi[:, 2:], state=mid, decoder=decoder)
    torch.testing.assert_close(torch.cat([first, second], 1), poses, atol=1e-6, rtol=0)
    for a, b in zip(end, state):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_state_is_used_and_eval_is_deterministic():
    torch.manual_seed(2)
    cfg = tiny()
    model = DBVIO(cfg).eval()
    rgb, depth, imu, phi = window(cfg, seq=2)
    zero = model.initial_state(2)
    assert all(not s.any() for s in zero)
    with torch.no_grad():
        a, _ = model(rgb, depth, imu, phi)
        b, _ = model(rgb, depth, imu, phi)
        c, _ = model(rgb, depth, imu, phi, state=tuple(torch.ones_like(s) for s in zero))
        model.train()
        d, _ = model(rgb, depth, imu, phi)
    torch.testing.assert_close(a, b)  # eval: no dropout, no batch statistics
    assert not torch.allclose(a, c)  # the output depends on the carried (h, c)
    assert not torch.allclose(a, d)  # training mode differs (dropout, BatchNorm batch statistics)


def test_pose_layout_rotation_and_translation_come_from_their_branches():
    torch.manual_seed(3)
    cfg = tiny(dropout=0.0)
    model = DBVIO(cfg).eval()
    rgb, depth, imu, phi = window(cfg, seq=2)
    with torch.no_grad():
        base, _ = model(rgb, depth, imu, phi)
        model.branch_trans.head[-1].bias.add_(1.0)
        shifted, _ = model(rgb, depth, imu, phi)
    torch.testing.assert_close(shifted[..., :3], base[..., :3])  # rotvec untouched
    torch.testing.assert_close(shifted[..., 3:], base[..., 3:] + 1.0)  # trans is the trans head


def test_freeze_frontend_keeps_weights_and_batchnorm_statistics():
    torch.manual_seed(4)
    cfg = tiny()
    model = DBVIO(cfg)
    model.freeze_frontend()
    model.train()
    assert all(not m.training for m in model.frontend_modules())
    assert model.branch_rot.training and model.inertial_age.training
    bn = model.rgb_encoder.conv1[1]
    before = bn.running_mean.clone()
    rgb, depth, imu, phi = window(cfg)
    poses, _ = model(rgb, depth, imu, phi)
    poses.sum().backward()
    torch.testing.assert_close(bn.running_mean, before)
    assert all(p.grad is None for p in model.frontend_parameters())
    assert all(p.grad is not None for p in model.branch_rot.parameters())
    model.freeze_frontend(False)
    assert all(p.requires_grad for p in model.frontend_parameters()) and model.rgb_encoder.training


def test_input_errors_are_clear():
    cfg = tiny()
    model = DBVIO(cfg)
    rgb, depth, imu, phi = window(cfg)
    with pytest.raises(InputError, match="depth"):
        model(rgb, None, imu, phi)
    with pytest.raises(InputError, match="phi"):
        model(rgb, depth, imu, None)
    with pytest.raises(InputError, match="imu"):
        model(rgb, depth, imu[:, :, :5], phi)
    with pytest.raises(InputError, match="rgb_pair"):
        model.encode_visual(torch.zeros(1, 6, 16, 16), None)
    with pytest.raises(InputError, match="decoder"):
        model(rgb, depth, imu, phi, decoder="triple")
    with pytest.raises(InputError, match="use_db"):
        DBVIO(tiny(use_db=False)).initial_state(1, "dual")
    with pytest.raises(StateError):
        model.step(torch.cat([rgb[:, 0], rgb[:, 1]], 1), torch.cat([depth[:, 0], depth[:, 1]], 1), imu[:, 0],
                   phi[:, 0], model.initial_state(2, "single"), "dual")
    with pytest.raises(InputError, match="layers, B, hidden"):
        LSTMStepCell(4, 8, 2)(torch.zeros(3, 4), torch.zeros(1, 3, 8), torch.zeros(1, 3, 8))


def test_lstm_step_cell_equals_nn_lstm():
    """The explicit-state cell stack computes what nn.LSTM computes (same weights, no dropout)."""
    torch.manual_seed(5)
    cell = LSTMStepCell(5, 7, 2).double().eval()
    lstm = torch.nn.LSTM(5, 7, 2, batch_first=True).double()
    for i, c in enumerate(cell.cells):
        for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(lstm, f"{n}_l{i}").data.copy_(getattr(c, n))
    x = torch.randn(3, 6, 5, dtype=torch.float64)
    h0, c0 = torch.randn(2, 3, 7, dtype=torch.float64), torch.randn(2, 3, 7, dtype=torch.float64)
    ref, (hr, cr) = lstm(x, (h0, c0))
    h, c = h0, c0
    for t in range(6):
        y, h, c = cell(x[:, t], h, c)
        torch.testing.assert_close(y, ref[:, t])
    torch.testing.assert_close(h, hr)
    torch.testing.assert_close(c, cr)


def test_cross_modal_fusion_mixes_both_modalities():
    torch.manual_seed(6)
    cmf = CrossModalFusion(32, 16, 8, 2).eval()
    f_v, f_i = torch.randn(3, 32), torch.randn(3, 16)
    out = cmf(f_v, f_i)
    assert out.shape == (3, 48)
    # both halves of the output depend on both inputs (the attention is bidirectional)
    jv = torch.autograd.functional.jacobian(lambda v: cmf(v, f_i), f_v)  # (3, 48, 3, 32)
    ji = torch.autograd.functional.jacobian(lambda i: cmf(f_v, i), f_i)
    assert jv[0, 32:, 0].abs().sum() > 0 and ji[0, :32, 0].abs().sum() > 0
    # rows of the batch do not interact
    assert jv[0, :, 1].abs().sum() == 0


def test_branch_exports_to_onnx_and_matches_onnxruntime(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(7)
    branch = Branch(3, 32, 16, 8, 2, hidden_size=16, lstm_layers=2, dropout=0.2).eval()
    args = (torch.randn(2, 32), torch.randn(2, 16), torch.randn(2, 2, 16), torch.randn(2, 2, 16))
    path = tmp_path / "branch.onnx"
    torch.onnx.export(branch, args, str(path), input_names=["f_v", "f_i", "h", "c"],
                      output_names=["out", "h_out", "c_out"], dynamo=False)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {n: a.numpy() for n, a in zip(["f_v", "f_i", "h", "c"], args)})
    with torch.no_grad():
        ref = branch(*args)
    for g, r in zip(got, ref):
        torch.testing.assert_close(torch.from_numpy(g), r, atol=1e-5, rtol=1e-4)


def test_rotation_prior_matches_the_runtime_numpy_definition():
    """The torch prior inside the model and the NumPy one the runtime feeds are one definition."""
    import numpy as np

    from dbvio_runtime.imu import AttitudeIntegrator, age_relative_rotation
    from dbvio_runtime.geometry import so3_exp

    rng = np.random.default_rng(0)
    integ = AttitudeIntegrator(so3_exp(rng.normal(size=3)), so3_exp(np.array([0.0, 0.0, 3.1])))  # near pi
    windows = []
    t = 0.0
    for _ in range(6):
        w = np.column_stack([t + np.linspace(0, 0.1, 11), rng.normal(size=(11, 3)) * 2.0, np.zeros((11, 3))])
        R_before = integ.attitude
        phi = integ.step(w)
        windows.append(phi)
        np.testing.assert_allclose(so3_exp(age_relative_rotation(phi)), R_before.T @ integ.attitude, atol=1e-9)
        t += 0.1
    phi = np.stack(windows)
    model = DBVIO(ModelConfig(height=32, width=64, width_mult=0.125))
    ours = model.rotation_prior(torch.from_numpy(phi)).numpy()
    np.testing.assert_allclose(ours, age_relative_rotation(phi), atol=1e-9)


def test_rotation_prior_is_float32_under_bf16_autocast():
    """bf16 autocast must not round the AGE prior (it is as large as what the branch corrects)."""
    model = DBVIO(ModelConfig(height=32, width=64, width_mult=0.125))
    phi = torch.cumsum(torch.randn(4, 11, 3) * 0.02, 1)
    ref = model.rotation_prior(phi)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = model.rotation_prior(phi)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    # what the guard prevents: the same product in bf16 is off by far more than float32 rounding
    with torch.autocast("cpu", dtype=torch.bfloat16):
        from dbvio_train.geometry_torch import so3_exp, so3_log

        raw = so3_log(so3_exp(phi[:, 0]).transpose(-1, -2) @ so3_exp(phi[:, -1])).float()
    assert (raw - ref).abs().max() > 1e-4


def test_rotation_branch_starts_at_the_age_prior():
    cfg = ModelConfig(height=32, width=64, width_mult=0.125, visual_dim=32, imu_dim=32, cmf_dim=16,
                      cmf_heads=2, hidden_size=16)
    model = DBVIO(cfg).eval()
    b, k1 = 2, cfg.imu_samples
    phi = torch.cumsum(torch.randn(b, k1, 3) * 0.01, 1)
    out, _ = model.step(torch.randn(b, 6, 32, 64), torch.rand(b, 2, 32, 64), torch.randn(b, k1, 6), phi,
                        model.initial_state(b))
    torch.testing.assert_close(out[:, :3], model.rotation_prior(phi))
    off = DBVIO(cfg.replace(age_rotation_prior=False))
    assert not off.branch_rot.rotation_residual and model.branch_rot.rotation_residual


def test_window_age_frame_is_the_attitude_integrated_from_each_window_start():
    """``age_frame="window"``: the AGE encoder reads each window's attitude from identity at its first sample --
    the same numbers the runtime's NumPy AGE gives with R_0 = I -- so a rotated start changes nothing."""
    import numpy as np

    from dbvio_runtime.geometry import so3_exp
    from dbvio_runtime.imu import AttitudeIntegrator, integrate_attitude

    rng = np.random.default_rng(1)
    R_bc = so3_exp(rng.normal(size=3))
    w = np.column_stack([np.linspace(0, 0.1, 11), rng.normal(size=(11, 3)), rng.normal(size=(11, 3)) + [0, 0, 9.8]])
    starts = (so3_exp(np.array([0.0, 0.0, 3.1])), so3_exp(rng.normal(size=3)))  # near pi and anywhere
    phis = [AttitudeIntegrator(R_bc, R0).step(w) for R0 in starts]
    want = integrate_attitude(np.eye(3), w[:, 1:4], w[:, 0], R_bc).phi
    for phi in phis:
        got = DBVIO.window_attitude(torch.from_numpy(phi)[None]).numpy()[0]
        np.testing.assert_allclose(got, want, atol=1e-9)
    model = DBVIO(tiny(age_frame="window")).eval()
    imu = torch.from_numpy(w[None, :, 1:]).float()
    a, b = (model.encode_age(imu, torch.from_numpy(p)[None].float()) for p in phis)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    carried = DBVIO(tiny()).eval()
    carried.load_state_dict(model.state_dict())
    assert (carried.encode_age(imu, torch.from_numpy(phis[0])[None].float())
            - carried.encode_age(imu, torch.from_numpy(phis[1])[None].float())).abs().max() > 1e-3
    with pytest.raises(InputError, match="age_frame"):
        ModelConfig(age_frame="sequence")


def test_a_window_age_model_is_refused_by_the_export():
    from dbvio_runtime.errors import ExportError
    from dbvio_export.graphs import build_pieces

    with pytest.raises(ExportError, match="age_frame"):
        build_pieces(DBVIO(tiny(age_frame="window")))


def test_age_encoder_warm_started_from_the_raw_one_computes_the_raw_encoding_for_any_attitude():
    """``init_age_from_raw`` is function-preserving (f_i == f~_i whatever phi is), and training can still
    reach the attitude inputs: their first-layer weights start at zero but get gradients."""
    cfg = tiny(use_db=True, use_dgf=False, use_age=True)
    torch.manual_seed(0)
    model = DBVIO(cfg).eval()
    _, _, imu, phi = window(cfg)
    imu, phi = imu[:, 0], phi[:, 0]
    assert not torch.allclose(model.encode_age(imu, phi), model.inertial_raw(imu))  # fresh: another function
    model.init_age_from_raw()
    raw = model.inertial_raw(imu)
    for attitude in (phi, torch.zeros_like(phi), 3.0 * phi):
        torch.testing.assert_close(model.encode_age(imu, attitude), raw, rtol=0, atol=0)
    first = model.inertial_age.conv[0].weight
    assert torch.count_nonzero(first[:, 6:]) == 0
    model.encode_age(imu, phi).square().sum().backward()
    assert first.grad[:, 6:].abs().max() > 0
    with pytest.raises(InputError, match="no AGE encoder"):
        DBVIO(tiny(use_age=False)).init_age_from_raw()
