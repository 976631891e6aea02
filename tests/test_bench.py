"""Benchmark harness: timing statistics, memory probes, and a --quick smoke run of benchmarks/run.py."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.memory import peak_rss_mb, rss_mb
from benchmarks.timing import interleaved, summarize, time_fn

REPO = Path(__file__).resolve().parents[1]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(min_value=1e-6, max_value=10.0), min_size=1, max_size=50))
def test_summarize_matches_numpy_definitions(times_s):
    t = summarize("x", times_s)
    ms = np.asarray(times_s) * 1e3
    assert t.n == len(times_s)
    assert t.median_ms == pytest.approx(np.median(ms))
    assert t.p90_ms == pytest.approx(np.percentile(ms, 90))
    assert t.min_ms <= t.median_ms <= t.p90_ms + 1e-9


def test_summarize_rejects_empty():
    with pytest.raises(ValueError):
        summarize("x", [])


def test_time_fn_keeps_warmup_apart():
    calls = []
    t = time_fn("f", lambda: calls.append(1), repeats=4, warmup=2)
    assert len(calls) == 6 and t.n == 4 and t.first_ms is not None


def test_interleaved_runs_every_variant_in_blocks():
    order: list[str] = []
    res = interleaved({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, repeats=5, block=2)
    assert res["a"].n == res["b"].n == 5
    timed = order[2:]  # after one warm-up call each
    assert timed[:4] == ["a", "a", "b", "b"] and timed.count("a") == timed.count("b") == 5


def test_rss_probes_see_an_allocation():
    before_peak = peak_rss_mb()
    buf = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    now = rss_mb()
    assert now > 0 and peak_rss_mb() >= before_peak and peak_rss_mb() >= now - 1e-6
    assert peak_rss_mb() - before_peak > 30 or before_peak > now  # the peak rose unless it was already higher
    del buf


@pytest.mark.slow
def test_quick_benchmark_run_writes_report(tmp_path):
    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "run.py"), "--out", str(out), "--quick",
                           "--repeats", "3", "--soak-steps", "40"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((out / "bench.json").read_text())
    small = doc["configs"]["small"]
    for key in ("torch_eager_ms", "torch_bf16_ms", "ort_fp32_ms", "ort_int8_ms", "floor_ms", "glue_ms", "rss_mb"):
        assert np.isfinite(small[key]) and small[key] > 0, key
    assert 0.0 <= small["glue_fraction"] < 1.0
    graphs = small["breakdown"]["ort_fp32"]["graphs"]
    assert {"rgb_encoder", "depth_encoder", "visual_fusion", "branch_rot", "branch_trans"} <= set(graphs)
    assert small["soak"]["steps"] == 40 and small["soak"]["peak_rss_mb"] >= small["soak"]["steady_rss_mb"]
    q8 = json.loads((Path(small["model_dir"]) / "int8" / "manifest.json").read_text())
    assert q8["precision"] == "int8" and any(g["precision"] == "int8" for g in q8["graphs"])
    assert doc["peak_gemm"]["peak_gflops"] > 0 and doc["import"]["dbvio_runtime"]["torch_loaded"] is False
    md = (out / "bench.md").read_text()
    assert "| small |" in md and "torch bf16" in md
    assert small["ort_int8_qlinearconv_ms"] > 0 and "every conv a QLinearConv" in md
    # issue 19: what from_dir picks beside the forced variants, floors, tails, int8 memory, stereo, CPU flags
    for key in ("default_int8_ms", "int8_floor_ms", "int8_p99_ms", "int8_peak_rss_mb", "stereo_depth_ms",
                "default_int8_with_stereo_ms"):
        assert np.isfinite(small[key]) and small[key] > 0, key
    assert small["int8_p99_ms"] >= small["int8_p50_ms"]
    assert small["default_int8_with_stereo_ms"] > small["stereo_depth_ms"]
    assert small["fastest_int8_ms"] == min(small[k] for k in ("ort_int8_ms", "ort_int8_qlinearconv_ms",
                                                              "int8_low_memory_ms",
                                                              "openvino_int8_ms", "openvino_int8_lowered_ms",
                                                              "openvino_int8_encoders_ms") if small.get(k))
    # the int8 memory figures are those of the configurations whose steps are timed (same threads)
    assert small["int8_soak_threads"] == small["soak_int8_low_memory"]["threads"] == 2
    assert small["soak_int8_low_memory"]["parallel"] is False and small["soak_int8"]["parallel"] is True
    assert small["int8_low_memory_peak_rss_mb"] > 0 and small["int8_low_memory_ms"] > 0
    assert set(small["default_int8_choices"]) == set(graphs) and "as `Odometer.from_dir` picks it" in md
    assert doc["peak_int8_gemm"]["peak_gops"] > 0 and isinstance(doc["environment"]["cpu_flags"], list)
    if importlib.util.find_spec("openvino") is not None:  # the OpenVINO columns (same run, same inputs)
        for key in ("openvino_fp32_ms", "openvino_int8_ms"):
            assert np.isfinite(small[key]) and small[key] > 0, key
        assert 0.0 <= small["openvino_max_abs_diff"] < 1e-3 and small["openvino_int8_max_abs_diff"] < 1e-2
        assert set(small["openvino_parity"]["openvino_fp32"]["graphs"]) == set(graphs)
        assert small["encoders_ms"]["openvino_fp32"] > 0 and "OpenVINO" in md
        backends = small["graph_backends"]  # the ORT columns are onnxruntime only, the OpenVINO ones OpenVINO only
        assert set(backends["ort_fp32"].values()) == set(backends["ort_int8"].values()) == {"CPUExecutionProvider"}
        assert set(backends["openvino_fp32"].values()) == {"OpenVINO CPU"}
    else:
        assert small["openvino_fp32_ms"] is None and small["openvino_skipped"]


def test_conv_gemm_layer_benchmark_covers_every_encoder_layer():
    from benchmarks.conv_gemm import encoder_layers, measure, render

    rows = measure("small", threads=1, repeats=2)
    assert [(r["c_in"], r["c_out"]) for r in rows] == [(r["c_in"], r["c_out"]) for r in encoder_layers("small")]
    assert len(rows) == 9 and rows[0]["c_in"] == 6 and rows[0]["h"] == 64
    for r in rows:
        assert r["qlinearconv_ms"] > 0 and r["conv_gemm_ms"] > 0 and r["macs"] > 0
        assert r["lowered_by_default"] is False  # the small config's layers are below the MAC threshold
    assert render(rows).count("\n") == len(rows) + 1


@pytest.mark.slow
def test_int8_accuracy_compares_both_models_on_a_euroc_sequence(tmp_path):
    import torch

    from benchmarks.int8_accuracy import compare, run_sequence
    from dbvio_train.data.euroc import load_euroc
    from dbvio_train.data.synthetic.world import make_sequence
    from dbvio_train.data.synthetic.writer import write_euroc
    from dbvio_train.model import DBVIO
    from dbvio_train.model.config import ModelConfig
    from dbvio_export.to_onnx import export_model

    torch.manual_seed(0)
    root = export_model(DBVIO(ModelConfig.small()).eval(), tmp_path / "m", int8=True, exporter="torchscript")
    seq_dir = write_euroc(make_sequence("mav", seconds=2.0, height=64, width=128, seed=5), tmp_path / "seq")
    res = compare(root, root / "int8", seq_dir, threads=1)
    for tag in ("fp32", "int8"):
        assert np.isfinite(res[tag]["ate_rmse_m"]) and res[tag]["ate_rmse_m"] >= 0
    f, q = res["fp32"]["ate_rmse_m"], res["int8"]["ate_rmse_m"]
    assert res["ate_increase"] == pytest.approx((q - f) / f)
    seq = load_euroc(seq_dir)
    est = run_sequence(root, seq, threads=1)
    assert est.shape == (len(seq.times_s), 4, 4)
    np.testing.assert_allclose(est[0], seq.T_world_cam[0], atol=1e-9)  # anchored at the first GT pose
