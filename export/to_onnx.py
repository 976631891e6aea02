"""Export a trained ``DBVIO`` into a model folder: separate ONNX graphs + ``manifest.json``.

    python export/to_onnx.py --checkpoint CKPT --out DIR [--int8] [--torchscript]
    dbvio-export --checkpoint CKPT --out DIR

The folder is what :class:`dbvio_runtime.Odometer` loads.  Graph pieces and tensor names:
:mod:`export.graphs`; manifest schema: :mod:`dbvio_runtime.manifest`.  Every graph is
exported in ``eval()`` mode with a dynamic batch axis by the dynamo exporter
(``torch.onnx.export(dynamo=True)``, opset 18), falling back to the TorchScript-based
exporter for a module dynamo cannot handle; the manifest records which was used.  Each
graph is checked with ``onnx.checker`` and run once in onnxruntime against its torch
module: each output must satisfy ``max|ort - torch| <= PARITY_ATOL + PARITY_RTOL * max|torch|``
(the max abs difference is recorded as ``parity_max_abs``).

``--int8`` adds ``DIR/int8/``: a complete second model folder whose convolutions are statically
quantised (QDQ, per-channel weights, calibrated on synthetic or given frames) and whose other
matrix products (fusion projection, inertial encoders, decoder branches) get dynamic int8
weights; ``--int8-static-only`` keeps those fp32.  The large int8 convolutions are lowered to
im2col + integer GEMM (faster kernel, same arithmetic); ``--int8-qlinearconv`` keeps them QDQ
``Conv`` (see :mod:`export.quantize`, :mod:`export.conv_gemm`).
``--torchscript`` adds ``DIR/torchscript/<graph>.pt`` (``torch.jit.trace`` of the same pieces).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbvio_runtime.manifest import BATCH_DIM, FORMAT_VERSION, MANIFEST_NAME, Manifest
from dbvio_runtime.preprocess import RGB_OFFSET, RGB_SCALE, DepthNormalisation

if __package__ in (None, ""):  # run as a script: python export/to_onnx.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.graphs import GraphPiece, build_pieces, logvar_outputs, pose_outputs  # noqa: E402

OPSET = 18
#: Parity bound per output tensor: ``max|ort - torch| <= PARITY_ATOL + PARITY_RTOL * max|torch|``.
#: Why relative: fp32 rounding scales with the values a graph computes, and kernels differ per CPU
#: (a trained inertial encoder measured 1.8e-4 abs on an AVX-512 CPU without VNNI, with outputs in
#: the tens).  Measured here on the test models: 1e-7 .. 2e-6 of max|torch| (torch fp32 itself is
#: as far from float64), so 1e-4 leaves 50x headroom; a wrong export (a missing bias, a weight
#: off by 1 %) is off by 1e-3 or more of it and fails (tests/test_export.py perturbs a graph).
#: The floor covers outputs that are ~0 (zero-initialised residual heads).
PARITY_RTOL = 1e-4
PARITY_ATOL = 1e-5


def parity_error(ref: np.ndarray, got: np.ndarray) -> tuple[float, float]:
    """``(max abs difference, its bound)`` for one output (see :data:`PARITY_RTOL`)."""
    ref = np.asarray(ref, dtype=np.float64)
    err = float(np.abs(ref - np.asarray(got, dtype=np.float64)).max(initial=0.0))
    return err, PARITY_ATOL + PARITY_RTOL * float(np.abs(ref).max(initial=0.0))


class ExportError(RuntimeError):
    """A graph failed to export or disagrees with its torch module."""


def _onnx_dtype_name(elem_type: int) -> str:
    import onnx

    return {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.FLOAT16: "float16", onnx.TensorProto.INT64: "int64",
            onnx.TensorProto.INT32: "int32", onnx.TensorProto.UINT8: "uint8", onnx.TensorProto.BOOL: "bool"}[elem_type]


def _io_specs(model_proto: Any, batch_dims: dict[str, int]) -> tuple[list[dict], list[dict]]:
    """Names/shapes/dtypes from the ONNX proto; symbolic dims become ``"batch"``."""
    def spec(v: Any) -> dict:
        dims = []
        for d in v.type.tensor_type.shape.dim:
            dims.append(int(d.dim_value) if d.HasField("dim_value") else BATCH_DIM)
        return {"name": v.name, "shape": dims, "dtype": _onnx_dtype_name(v.type.tensor_type.elem_type)}

    init = {i.name for i in model_proto.graph.initializer}
    return ([spec(v) for v in model_proto.graph.input if v.name not in init],
            [spec(v) for v in model_proto.graph.output])


def _export_dynamo(piece: GraphPiece, path: Path) -> None:
    batch = torch.export.Dim("batch", min=1, max=4096)
    dyn = tuple({ax: batch} for ax in piece.batch_axes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(piece.module, piece.example_inputs, dynamo=True, opset_version=OPSET,
                                 input_names=piece.input_names, output_names=piece.output_names,
                                 dynamic_shapes=dyn, external_data=False, verbose=False)
        prog.save(str(path), external_data=False)


def _export_legacy(piece: GraphPiece, path: Path) -> None:
    dyn = {n: {ax: BATCH_DIM} for n, ax in zip(piece.input_names, piece.batch_axes)}
    for out in piece.output_names:
        dyn[out] = {1 if out.endswith("_out") else 0: BATCH_DIM}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(piece.module, piece.example_inputs, str(path), dynamo=False, opset_version=OPSET,
                          input_names=piece.input_names, output_names=piece.output_names,
                          dynamic_axes=dyn, do_constant_folding=True)


def export_piece(piece: GraphPiece, path: Path, exporter: str = "auto") -> tuple[str, float]:
    """Export one piece to ``path``; returns the exporter used ("dynamo": ``torch.onnx.export(dynamo=True)``,
    "torchscript": the TorchScript-based ``dynamo=False`` exporter) and the parity max abs error."""
    import onnx

    piece.module.eval()
    errors = []
    for kind in (("dynamo", "torchscript") if exporter == "auto" else (exporter,)):
        try:
            (_export_dynamo if kind == "dynamo" else _export_legacy)(piece, path)
            proto = onnx.load(str(path))
            onnx.checker.check_model(proto, full_check=True)
            return kind, _check_parity(piece, path)
        except Exception as e:  # try the next exporter, report all failures
            errors.append(f"{kind}: {type(e).__name__}: {e}")
    raise ExportError(f"graph {piece.name!r} failed to export: " + " | ".join(errors))


def _ort_session(path_or_bytes: Any) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path_or_bytes) if isinstance(path_or_bytes, Path) else path_or_bytes, so,
                                providers=["CPUExecutionProvider"])


def _check_parity(piece: GraphPiece, path: Path, batch: int = 3) -> float:
    """Run the graph on fresh random inputs of another batch size vs the torch module."""
    g = torch.Generator().manual_seed(123)
    ins = []
    for x, ax in zip(piece.example_inputs, piece.batch_axes):
        shape = list(x.shape)
        shape[ax] = batch
        ins.append(torch.randn(*shape, generator=g) * x.std().clamp(min=1e-3) + x.mean())
    with torch.no_grad():
        ref = piece.module(*ins)
    ref = ref if isinstance(ref, tuple) else (ref,)
    sess = _ort_session(path)
    got = sess.run(piece.output_names, {n: t.numpy() for n, t in zip(piece.input_names, ins)})
    worst = 0.0
    for name, r, o in zip(piece.output_names, ref, got):
        err, bound = parity_error(r.numpy(), o)
        if not err <= bound:  # also catches NaN
            raise ExportError(f"graph {piece.name!r} output {name!r}: onnxruntime vs torch max abs {err:.3g} > "
                              f"{bound:.3g} (= {PARITY_ATOL:g} + {PARITY_RTOL:g} * max|torch|)")
        worst = max(worst, err)
    return worst


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _graph_entry(name: str, path: Path, root: Path, exporter: str, precision: str = "fp32") -> dict[str, Any]:
    import onnx

    proto = onnx.load(str(path))
    inputs, outputs = _io_specs(proto, {})
    opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), OPSET)
    return {"name": name, "file": path.relative_to(root).as_posix(), "sha256": _sha256(path), "opset": int(opset),
            "precision": precision, "exporter": exporter, "inputs": inputs, "outputs": outputs}


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return _jsonable(x.detach().cpu().tolist())
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)


def _write_manifest(root: Path, doc: dict[str, Any]) -> Path:
    path = root / MANIFEST_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _manifest_doc(model: Any, graphs: list[dict], pieces: list[GraphPiece], meta: dict[str, Any],
                  T_body_cam: np.ndarray, depth_norm: DepthNormalisation, precision: str,
                  imu_rate_hint_hz: float | None) -> dict[str, Any]:
    cfg = model.cfg
    states = []
    for p in pieces:
        for sin, sout in p.states:
            states.append({"graph": p.name, "input": sin, "output": sout,
                           "shape": [cfg.lstm_layers, BATCH_DIM, cfg.hidden_size], "dtype": "float32"})
    model_id = hashlib.sha256("".join(g["sha256"] for g in graphs).encode()).hexdigest()
    return {
        "format_version": FORMAT_VERSION,
        "model_id": model_id,
        "precision": precision,
        "model_config": cfg.to_dict(),
        "switches": {"use_db": bool(cfg.use_db), "use_dgf": bool(cfg.use_dgf), "use_age": bool(cfg.use_age)},
        "decoder": "dual" if any(p.name == "branch_rot" for p in pieces) else "single",
        "graphs": graphs,
        "states": states,
        "pose_outputs": pose_outputs(pieces),
        "pose_convention": "[rotvec (rad, so(3) log), trans (m)] of frame t in camera frame t-1",
        **({"uncertainty": uncertainty_section(logvar_outputs(pieces))} if logvar_outputs(pieces) else {}),
        "preprocessing": {
            "input_size_hw": [cfg.height, cfg.width],
            "color_order": "RGB",
            "rgb_normalisation": {"scale": RGB_SCALE, "offset": RGB_OFFSET, "formula": "x / 255 - 0.5"},
            "resize": "cv2.INTER_AREA",
            "pair_layout": "channels [frame t-1, frame t]",
            "depth_normalisation": {**depth_norm.to_dict(),
                                    "formula": "min_depth_m / clip(depth_m, min, max); holes -> 0"},
            "depth_source": "required" if cfg.use_dgf else "none",
            # the camera the network learned to see (K at the input size) and the frame interval its
            # displacements are per: the runtime remaps other cameras into it and matches the rate
            "camera": meta.get("camera"),
            "frame_interval_s": meta.get("frame_interval_s"),
        },
        "imu": {"samples_per_pair": cfg.imu_samples, "rate_hint_hz": imu_rate_hint_hz,
                "channels": ["gyro_xyz_rad_s", "acc_xyz_m_s2"], "phi_channels": ["phi_xyz_rad"],
                "window_rule": "k+1 samples on the uniform grid over [t_prev, t] (dbvio_runtime.imu.resample_imu)"},
        "T_body_cam": np.asarray(T_body_cam, dtype=np.float64).tolist(),
        "initial_state": "zeros",
        "meta": _jsonable(meta),
    }


def uncertainty_section(logvars: list[str], rot: float = 1.0, trans: float = 1.0,
                        calibration: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest's ``uncertainty`` entry (schema: :mod:`dbvio_runtime.manifest`); the variance scale
    starts at 1 and is set by :func:`export.uncertainty.set_variance_scale` once calibrated."""
    return {"logvar_outputs": list(logvars), "variance_scale": {"rot": float(rot), "trans": float(trans)},
            "covariance": "diag(exp(logvar)) * variance_scale of [rotvec (rad^2), trans (m^2)], frame t-1",
            "calibration": calibration}


def export_model(model: Any, out_dir: str | Path, meta: dict[str, Any] | None = None, int8: bool = False,
                 calibration: Any = None, torchscript: bool = False, decoder: str | None = None,
                 exporter: str = "auto", int8_dynamic: bool = True, int8_conv_gemm: bool = True) -> Path:
    """Export ``model`` (a ``DBVIO``) into ``out_dir``; returns the folder.

    ``meta`` is stored as the manifest's training metadata (dataset, commit, metrics...);
    its optional ``T_body_cam`` (4x4), ``imu_rate_hz``, ``camera`` (the virtual camera at the
    input size) and ``frame_interval_s`` fill the matching manifest fields (identity / absent
    otherwise; :func:`dbvio_train.data.rig.rig_meta` makes them).  The depth normalisation is
    the model's own (``model.cfg.depth_normalisation``); a ``meta["depth_normalisation"]`` that
    disagrees with it is an error, never silently preferred.
    ``calibration`` (for ``int8``): see :func:`export.quantize.calibration_inputs`.
    """
    meta = dict(meta or {})
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    root = root.resolve()
    was_training = model.training
    model.eval()
    try:
        pieces = build_pieces(model, decoder)
        graphs = []
        for p in pieces:
            path = root / f"{p.name}.onnx"
            used, err = export_piece(p, path, exporter)
            entry = _graph_entry(p.name, path, root, used)
            entry["parity_max_abs"] = err
            graphs.append(entry)
        T_bc = np.asarray(meta.get("T_body_cam", np.eye(4)), dtype=np.float64)
        depth_norm = model.cfg.depth_normalisation
        dn = meta.get("depth_normalisation")
        if dn and DepthNormalisation(float(dn["min_depth_m"]), float(dn["max_depth_m"])) != depth_norm:
            raise ValueError(f"meta depth_normalisation {dn} disagrees with the model's own {depth_norm}")
        if dn and dn.get("train_median_input") is not None:  # the training data's statistic (rig_meta)
            depth_norm = DepthNormalisation(depth_norm.min_depth_m, depth_norm.max_depth_m,
                                            float(dn["train_median_input"]))
        rate = meta.get("imu_rate_hz")
        doc = _manifest_doc(model, graphs, pieces, meta, T_bc, depth_norm, "fp32", rate)
        if torchscript:
            doc["torchscript"] = export_torchscript(pieces, root)
        _write_manifest(root, doc)
        Manifest.load(root)  # what the runtime will check, checked now
        if int8:
            from export.quantize import export_int8

            int8_dir = export_int8(root, doc, calibration, dynamic=int8_dynamic, conv_gemm=int8_conv_gemm)
            doc["variants"] = {"int8": (int8_dir / MANIFEST_NAME).relative_to(root).as_posix()}
            _write_manifest(root, doc)
    finally:
        model.train(was_training)
    return root


def export_torchscript(pieces: list[GraphPiece], root: Path) -> list[dict[str, str]]:
    """``torch.jit.trace`` each piece into ``root/torchscript/<name>.pt`` (same names as the graphs)."""
    ts_dir = root / "torchscript"
    ts_dir.mkdir(exist_ok=True)
    out = []
    for p in pieces:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(p.module, p.example_inputs, check_trace=False)
        path = ts_dir / f"{p.name}.pt"
        buf = io.BytesIO()
        torch.jit.save(traced, buf)
        path.write_bytes(buf.getvalue())
        out.append({"name": p.name, "file": path.relative_to(root).as_posix(), "sha256": _sha256(path),
                    "inputs": p.input_names, "outputs": p.output_names})
    return out


def load_checkpoint_model(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """``(DBVIO in eval mode, checkpoint dict)``, loaded with ``weights_only=True`` (no code runs)."""
    try:
        from dbvio_train.train.checkpoint import load_checkpoint

        return load_checkpoint(path)
    except ImportError:  # training package without the checkpoint module: same contract, inline
        from dbvio_train.model import DBVIO, ModelConfig

        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        model = DBVIO(ModelConfig.from_dict(ckpt["model_config"]))
        model.load_state_dict(ckpt["model"])
        return model.eval(), ckpt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dbvio-export", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="checkpoint saved by dbvio-train")
    ap.add_argument("--out", required=True, help="model folder to write (graphs + manifest.json)")
    ap.add_argument("--int8", action="store_true",
                    help="also write DIR/int8/ (static QDQ convolutions, dynamic int8 matrix products)")
    ap.add_argument("--int8-static-only", action="store_true",
                    help="with --int8: keep the matrix products of the small graphs fp32")
    ap.add_argument("--int8-qlinearconv", action="store_true",
                    help="with --int8: keep every int8 convolution a QDQ Conv (QLinearConv) instead of lowering the "
                         "large ones to im2col + integer GEMM")
    ap.add_argument("--torchscript", action="store_true", help="also write DIR/torchscript/*.pt")
    ap.add_argument("--decoder", choices=("dual", "single"), default=None, help="default: the model's")
    ap.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default="auto")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    model, ckpt = load_checkpoint_model(args.checkpoint)
    meta = dict(ckpt.get("meta") or {})
    meta.setdefault("checkpoint", Path(args.checkpoint).name)
    root = export_model(model, args.out, meta=meta, int8=args.int8, torchscript=args.torchscript,
                        decoder=args.decoder, exporter=args.exporter, int8_dynamic=not args.int8_static_only,
                        int8_conv_gemm=not args.int8_qlinearconv)
    m = Manifest.load(root)
    print(f"wrote {root}: " + ", ".join(f"{g.name} ({g.exporter})" for g in m.graphs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
