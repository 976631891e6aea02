"""The int8 figures of issue 19 in ``benchmarks/run.py``: what ``from_dir`` picks, floors, tails, depth.

* ``default_int8``: the int8 folder as ``Odometer.from_dir`` loads it with default options --
  backend and conv form chosen per graph on this machine (:mod:`dbvio_runtime.selection`) --
  timed interleaved with every forced variant, so ``default_int8_ms`` can be compared with the
  fastest int8 variant of the same run;
* the int8 floor: the step's FLOPs over the best u8 x s8 GEMM rate measured here (onnxruntime's
  QGEMM or OpenVINO's int8 kernel, :func:`benchmarks.peak.measure_peak_int8_gemm`);
* the stereo depth source (:class:`dbvio_runtime.stereo.StereoDepthSource`, SGBM at the model's
  input size) alone and in front of the default int8 step, on a rendered left/right pair.
"""

from __future__ import annotations

from typing import Any, Callable

#: the int8 variants a user could run instead of the default (their fastest is the target's reference)
INT8_VARIANTS = ("ort_int8", "ort_int8_qlinearconv", "int8_low_memory", "openvino_int8", "openvino_int8_lowered",
                 "openvino_int8_encoders")
#: ``benchmarks/soak.py`` arguments of the memory-first int8 profile,
#: :meth:`~dbvio_runtime.options.OdometerOptions.low_memory`: onnxruntime only (OpenVINO's libraries
#: and CPU plugin alone cost ~50 MB of RSS), every conv a QLinearConv (the lowered conv-GEMM form's
#: im2col buffers cost activation memory), graphs one after the other (side by side, both encoders'
#: activations are live at once); its speed is ``int8_low_memory``'s, timed at the same threads
LOW_MEMORY_ARGS = ("--low-memory",)
#: the stereo baseline the synthetic pair is rendered with (KITTI's, m)
BASELINE_M = 0.54


def stereo_step(height: int, width: int, rectified_scale: float = 1.0) -> Callable[[], Any]:
    """One stereo depth computation on a rendered pair at the input size (the renderer is the training side's)."""
    from dbvio_runtime.stereo import StereoDepthSource
    from dbvio_train.data.synthetic import make_sequence

    seq = make_sequence("car", seconds=1.0, height=height, width=width, seed=3, stereo_baseline_m=BASELINE_M)
    src = StereoDepthSource(seq.camera, seq.camera, seq.T_right_left, min_depth_m=1.0, rectified_scale=rectified_scale)
    left, right = seq.load_rgb(0), seq.load_right_rgb(0)
    return lambda: src(left, right)


def results(med: dict[str, float], timings: dict[str, Any], flops: float, peak_int8: Any, int8_soak: dict[str, Any],
            choices: dict[str, Any], low_memory_soak: dict[str, Any] | None = None) -> dict[str, Any]:
    """The issue-19 keys of one config in bench.json, with the targets evaluated on this run.

    ``low_memory_soak`` (the :data:`LOW_MEMORY_ARGS` profile) puts the memory/speed trade beside
    the speed-first default: its peak RSS and its step time over the default's."""
    int8_floor_ms = flops / (peak_int8.peak_gops * 1e9) * 1e3
    measured = {k: med[k] for k in INT8_VARIANTS if k in med}
    fastest = min(measured, key=measured.get)
    d = timings["default_int8"]
    out: dict[str, Any] = {
        "default_int8_ms": round(med["default_int8"], 3),
        "int8_p50_ms": round(d.median_ms, 3), "int8_p99_ms": round(d.p99_ms, 3),
        "int8_floor_ms": round(int8_floor_ms, 3), "peak_int8_gemm": peak_int8.to_dict(),
        "int8_peak_rss_mb": int8_soak["peak_rss_mb"], "int8_steady_rss_mb": int8_soak["steady_rss_mb"],
        "int8_soak_threads": int8_soak["threads"],
        "int8_rss_drift_mb": int8_soak["steady_drift_mb"], "soak_int8": int8_soak,
        "stereo_depth_ms": round(med["stereo_depth"], 3),
        "stereo_depth_half_res_ms": round(med["stereo_depth_half_res"], 3),
        "default_int8_with_stereo_ms": round(med["default_int8_with_stereo"], 3),
        "default_int8_choices": choices,
        "fastest_int8_variant": fastest, "fastest_int8_ms": round(measured[fastest], 3),
    }
    if low_memory_soak is not None:
        out["int8_low_memory_peak_rss_mb"] = low_memory_soak["peak_rss_mb"]
        out["int8_low_memory_ms"] = round(med["int8_low_memory"], 3)
        out["int8_low_memory_over_default"] = round(med["int8_low_memory"] / med["default_int8"], 3)
        out["int8_low_memory_over_int8_floor"] = round(med["int8_low_memory"] / int8_floor_ms, 3)
        out["soak_int8_low_memory"] = low_memory_soak
    out["int8_targets"] = {
        "default_over_fastest_int8": round(med["default_int8"] / measured[fastest], 3),  # target <= 1.05
        "default_over_int8_floor": round(med["default_int8"] / int8_floor_ms, 3),  # target <= 1.6
        "int8_peak_rss_under_250_mb": int8_soak["peak_rss_mb"] < 250,
    }
    if low_memory_soak is not None:
        out["int8_targets"]["int8_low_memory_peak_rss_under_250_mb"] = low_memory_soak["peak_rss_mb"] < 250
    return out


def render(c: dict[str, Any]) -> str:
    """One paragraph of bench.md for a config."""
    t = c["int8_targets"]
    picks = ", ".join(f"{g} {v['backend']}{'' if v['variant'] == 'default' else ':' + v['variant']}"
                      for g, v in c["default_int8_choices"].items() if v["timings_ms"] or v["cached"])
    return (f"int8 as `Odometer.from_dir` picks it ({picks or 'onnxruntime everywhere'}): **{c['default_int8_ms']:.1f} ms** "
            f"(p50 {c['int8_p50_ms']:.1f}, p99 {c['int8_p99_ms']:.1f}); fastest int8 variant of the run "
            f"{c['fastest_int8_variant']} {c['fastest_int8_ms']:.1f} ms (default/fastest {t['default_over_fastest_int8']:.2f}, "
            f"target <= 1.05); int8 floor {c['int8_floor_ms']:.1f} ms at {c['peak_int8_gemm']['peak_gops']:.0f} GOP/s "
            f"(default/floor {t['default_over_int8_floor']:.2f}, target <= 1.6); int8 peak RSS "
            f"{c['int8_peak_rss_mb']:.0f} MB (target < 250: {'met' if t['int8_peak_rss_under_250_mb'] else 'not met'}), "
            f"drift {c['int8_rss_drift_mb']:.2f} MB; "
            + (f"memory-first profile (`OdometerOptions.low_memory()`: onnxruntime, QLinearConv, sequential) peak RSS "
               f"{c['int8_low_memory_peak_rss_mb']:.0f} MB at {c['int8_low_memory_ms']:.1f} ms "
               f"({c['int8_low_memory_over_default']:.2f}x the default's step); "
               if "int8_low_memory_peak_rss_mb" in c else "")
            + f"stereo depth {c['stereo_depth_ms']:.1f} ms "
            f"(matched at half resolution {c['stereo_depth_half_res_ms']:.1f} ms), default int8 step with it "
            f"{c['default_int8_with_stereo_ms']:.1f} ms  ")
