"""OpenVINO beside onnxruntime in ``benchmarks/run.py``: same graphs, threads, inputs and run.

The OpenVINO variants are the shipped ``Odometer.step`` over
:class:`~dbvio_runtime.openvino_backend.OpenVinoSession` graphs (same thread plan, same
synthetic stream), so their full-step medians are timed interleaved with the onnxruntime
variants and compose exactly as those do:

* ``openvino_fp32``: the fp32 folder;
* ``openvino_int8``: the int8 folder with every conv a QDQ ``Conv`` (``export_int8(...,
  conv_gemm=False)``, run.py's ``int8_qlinearconv`` folder): plain ONNX QDQ that OpenVINO
  folds into its own int8 kernels;
* ``openvino_int8_lowered``: the default int8 folder (im2col + ``com.microsoft``
  ``MatMulIntegerToFloat``), where this OpenVINO can read it (else listed as skipped);
* ``openvino_int8_encoders``: the QDQ folder with the two conv encoders on OpenVINO and every
  other graph on onnxruntime (each backend where it was faster per graph on the AMX machine:
  OpenVINO's int8 convolutions, onnxruntime's ``DynamicQuantizeMatMul`` for the dynamic int8
  matrix products, which OpenVINO runs as fp32 ``FullyConnected`` plus the quantisation's
  elementwise ops).

Parity: after the timed steps, every graph of the OpenVINO variant is run on the inputs the
onnxruntime variant's last step fed that graph, beside onnxruntime on the same inputs; the
largest absolute difference (and the output's scale) is reported per graph.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: OpenVINO variant -> (onnxruntime variant it is compared with, folder key)
PAIRS = {"openvino_fp32": "ort_fp32", "openvino_int8": "ort_int8_qlinearconv", "openvino_int8_lowered": "ort_int8",
         "openvino_int8_encoders": "ort_int8_qlinearconv"}
#: the graphs of the mixed variant that run on OpenVINO
MIXED_OPENVINO_GRAPHS = ("rgb_encoder", "depth_encoder")


def variant_folders(model_dir: Path, qdq: str) -> dict[str, tuple[Path, tuple[str, ...] | None]]:
    """Variant -> (model folder, graphs on OpenVINO (None: all)); ``qdq`` is the QDQ int8 sub-folder."""
    return {"openvino_fp32": (model_dir, None), "openvino_int8": (model_dir / qdq, None),
            "openvino_int8_lowered": (model_dir / "int8", None),
            "openvino_int8_encoders": (model_dir / qdq, MIXED_OPENVINO_GRAPHS)}


def openvino_version() -> str | None:
    try:
        import openvino
    except ImportError:
        return None
    return openvino.__version__.split("-")[0]


def load_variants(folders: dict[str, tuple[Path, tuple[str, ...] | None]], threads: int,
                  graph_cache: Any) -> tuple[dict[str, Any], dict[str, str]]:
    """``({variant: TimedOdometer}, {variant: why skipped})`` for the OpenVINO variants of ``folders``
    (:func:`variant_folders`); nothing when openvino is not installed."""
    from benchmarks.pipeline import TimedOdometer

    if openvino_version() is None:
        return {}, {k: "openvino is not installed" for k in folders}
    from dbvio_runtime.openvino_backend import OpenVinoUnsupportedGraphError

    odos, skipped = {}, {}
    for name, (folder, graphs) in folders.items():
        try:
            if graphs is None:
                odos[name] = TimedOdometer.load(folder, threads=threads, parallel=True, graph_cache=graph_cache,
                                                backend="openvino")
            else:
                odos[name] = TimedOdometer.load(folder, threads=threads, parallel=True, graph_cache=graph_cache,
                                                openvino_graphs=graphs)
        except OpenVinoUnsupportedGraphError as e:
            skipped[name] = str(e)[:300]
    return odos, skipped


def parity(ort_odo: Any, ov_odo: Any) -> dict[str, Any]:
    """Per OpenVINO graph: max |OpenVINO - onnxruntime| over its outputs on the ORT step's last
    inputs, the outputs' scale (max |onnxruntime|) and their ratio."""
    from dbvio_runtime.openvino_backend import OpenVinoSession

    per_graph = {}
    for g, ts in ort_odo.sessions.items():
        ov_s = ov_odo.sessions[g].inner
        if not isinstance(ov_s, OpenVinoSession):
            continue
        feeds = ts.last_feeds
        ref = ts.inner.run(feeds)
        got = ov_s.run(feeds)
        diff = float(max(np.abs(got[n] - ref[n]).max() for n in ref))
        scale = float(max(np.abs(ref[n]).max() for n in ref))
        per_graph[g] = {"max_abs_diff": diff, "max_abs_output": scale, "rel_diff": diff / scale if scale else None}
    return {"max_abs_diff": max(v["max_abs_diff"] for v in per_graph.values()),
            "max_rel_diff": max((v["rel_diff"] or 0.0) for v in per_graph.values()), "graphs": per_graph}


def results(odos: dict[str, Any], med: dict[str, float], bd: dict[str, Any], skipped: dict[str, str],
            encoders: list[str]) -> dict[str, Any]:
    """The ``openvino_*`` keys of one config in bench.json (None where a variant did not run)."""
    out: dict[str, Any] = {"openvino_version": openvino_version(), "openvino_skipped": skipped}
    for ov_name, ort_name in PAIRS.items():
        out[f"{ov_name}_ms"] = round(med[ov_name], 3) if ov_name in med else None
    par = {k: parity(odos[PAIRS[k]], odos[k]) for k in PAIRS if k in odos}
    out["openvino_max_abs_diff"] = par["openvino_fp32"]["max_abs_diff"] if "openvino_fp32" in par else None
    out["openvino_int8_max_abs_diff"] = par["openvino_int8"]["max_abs_diff"] if "openvino_int8" in par else None
    # relative to the outputs' scale (a random-init model's encoder features are ~1e-4)
    out["openvino_max_rel_diff"] = par["openvino_fp32"]["max_rel_diff"] if "openvino_fp32" in par else None
    out["openvino_parity"] = par
    # the encoders' wall time (side by side, one core each) and per-graph medians, both backends
    names = [k for k in (*PAIRS, *PAIRS.values()) if k in odos]
    out["encoders_ms"] = {k: round(odos[k].covered_median_ms(encoders), 3) for k in names} if encoders else {}
    out["graphs_ms"] = {k: {g: s["median_ms"] for g, s in bd[k]["graphs"].items()} for k in names}
    # what each graph of each compared variant really ran on (onnxruntime's provider or "OpenVINO CPU")
    out["graph_backends"] = {k: {g: ts.inner.providers[0] for g, ts in odos[k].sessions.items()} for k in names}
    ratios = {}
    if "openvino_fp32" in med:
        ratios["openvino_over_ort_fp32"] = round(med["openvino_fp32"] / med["ort_fp32"], 3)
    if "openvino_int8" in med:
        ratios["openvino_int8_over_ort_int8_qlinearconv"] = round(med["openvino_int8"] / med["ort_int8_qlinearconv"], 3)
        ratios["openvino_int8_over_ort_int8"] = round(med["openvino_int8"] / med["ort_int8"], 3)
    if "openvino_int8_encoders" in med:
        ratios["openvino_int8_encoders_over_ort_int8"] = round(med["openvino_int8_encoders"] / med["ort_int8"], 3)
    out["openvino_ratios"] = ratios
    return out


def render(c: dict[str, Any]) -> str:
    """One paragraph of bench.md for a config."""
    if c.get("openvino_fp32_ms") is None and c.get("openvino_int8_ms") is None:
        return f"OpenVINO: not measured ({'; '.join(f'{k}: {v}' for k, v in c.get('openvino_skipped', {}).items())})  "

    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    enc = c["encoders_ms"]
    rows = [f"OpenVINO {c['openvino_version']} (same run, threads, inputs; `Odometer.step` over OpenVINO sessions): "
            f"fp32 {ms(c['openvino_fp32_ms'])} ms vs ORT {c['ort_fp32_ms']:.1f}; int8 QDQ {ms(c['openvino_int8_ms'])} "
            f"vs ORT QLinearConv {c['ort_int8_qlinearconv_ms']:.1f} and ORT default {c['ort_int8_ms']:.1f}; int8 lowered "
            f"(MatMulIntegerToFloat) {ms(c.get('openvino_int8_lowered_ms'))}; int8 QDQ with OpenVINO encoders and "
            f"onnxruntime for the rest {ms(c.get('openvino_int8_encoders_ms'))}  ",
            "encoders side by side (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in enc.items()) + "  ",
            f"max |OpenVINO - ORT| fp32 {c['openvino_max_abs_diff']:.3g} ({c['openvino_max_rel_diff']:.2g} of the "
            "output's scale)"
            + ("" if c["openvino_int8_max_abs_diff"] is None else f", int8 {c['openvino_int8_max_abs_diff']:.3g}")
            + "; per graph (ms, OpenVINO vs ORT): "
            + ", ".join(f"{g} {v:.2f} vs {c['graphs_ms']['ort_fp32'][g]:.2f}"
                        for g, v in c["graphs_ms"].get("openvino_fp32", {}).items()) + "  "]
    if c["openvino_skipped"]:
        rows.append("skipped: " + "; ".join(f"{k}: {v}" for k, v in c["openvino_skipped"].items()) + "  ")
    return "\n".join(rows)
