"""Where a folder of precomputed depth maps came from, and the warning when a model meets another source.

Why: a DGF model learns the error profile of the depth it was trained on (stereo SGBM holes and
quantisation, a network's smooth relative depth).  ``dbvio-depth`` writes a small manifest beside
the maps (:data:`MANIFEST_NAME`: source, preset, model file and hash, tool version); training
records it in the checkpoint's ``meta["depth_source"]``, export copies ``meta`` into the model's
manifest, and ``dbvio-run`` compares it with the depth it is about to feed
(:func:`depth_source_mismatch`), so a model trained on stereo depth is not silently deployed on
network depth.  Torch-free: the runtime reads it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .errors import DataFormatError

#: the manifest file inside ``sequences/XX/depth_2/`` and ``mav0/depth0/``
MANIFEST_NAME = "dbvio_depth.json"
#: what a depth folder without a manifest is recorded as (sensor depth, or maps made elsewhere)
UNKNOWN = {"source": "unknown"}


def describe_source(spec: str, preset: str | None = None, model_path: str | Path | None = None,
                    model_sha256: str | None = None) -> dict[str, Any]:
    """The identity of a depth source: ``{"source": "stereo"|"onnx"|"given", "preset", "model", "model_sha256"}``."""
    d: dict[str, Any] = {"source": spec}
    if spec == "onnx":
        d["preset"] = preset
        d["model"] = None if model_path is None else Path(model_path).name
        if model_sha256 is not None:
            d["model_sha256"] = model_sha256
    return d


def read_depth_manifest(depth_dir: str | Path) -> dict[str, Any] | None:
    """The manifest of a depth folder, or ``None`` when it has none (DataFormatError when unreadable)."""
    p = Path(depth_dir) / MANIFEST_NAME
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataFormatError(f"unreadable depth manifest: {e}", p) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("source"), str):
        raise DataFormatError("depth manifest must be a JSON object with a 'source' string", p)
    return doc


def write_depth_manifest(depth_dir: str | Path, doc: dict[str, Any]) -> Path:
    """Write the manifest atomically (a crash leaves the old one or the new one, never half)."""
    p = Path(depth_dir) / MANIFEST_NAME
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, p)
    return p


def identity(doc: dict[str, Any] | None) -> dict[str, Any]:
    """The fields that make two depth sources the same (source, preset, model hash)."""
    if not doc:
        return dict(UNKNOWN)
    keys = ("source", "preset", "model_sha256") if doc.get("source") == "onnx" else ("source",)
    return {k: doc.get(k) for k in keys}


def common_source(docs: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """One provenance for a set of training sequences: the shared one, or ``{"source": "mixed", ...}``."""
    docs = [d if d else dict(UNKNOWN) for d in docs]
    if not docs:
        return None
    ids = [identity(d) for d in docs]
    if all(i == ids[0] for i in ids):
        return docs[0]
    return {"source": "mixed", "sources": ids}


def depth_source_mismatch(trained: dict[str, Any] | None, used: dict[str, Any]) -> str | None:
    """A warning when the model's training depth (its manifest's ``meta["depth_source"]``) is not ``used``.

    ``None`` when they agree, or when the model records nothing / an unknown source (nothing to compare).
    """
    if not trained or trained.get("source") in (None, "unknown"):
        return None
    if used.get("source") in (None, "unknown"):
        return None
    a, b = identity(trained), identity(used)
    if trained.get("source") == "onnx" and used.get("source") == "onnx" and not b.get("model_sha256"):
        a.pop("model_sha256", None), b.pop("model_sha256", None)  # the hash is compared only when both have it
    if a == b:
        return None
    def show(d: dict[str, Any]) -> str:
        return d["source"] + (f":{d.get('preset')}" if d.get("source") == "onnx" else "") + (
            f" ({d.get('model')})" if d.get("model") else "")
    return (f"the model was trained on {show(trained)} depth but runs on {show(used)} depth: DGF learned the "
            "training source's error profile, expect a degraded result (retrain, or run with the training source)")


def source_in_use(mode: str, depth_files: Any = None, onnx_path: str | Path | None = None,
                  preset: str | None = None) -> dict[str, Any]:
    """What ``dbvio-run`` is about to feed: ``given`` (the depth folder's own manifest, if it has one),
    ``stereo`` or ``onnx`` (with the model file's hash)."""
    if mode == "given":
        if depth_files:
            first = Path(depth_files[0])
            for d in (first.parent, first.parent.parent):  # KITTI depth_2/x.npy, EuRoC depth0/data/x.npy
                doc = read_depth_manifest(d)
                if doc is not None:
                    return doc
        return dict(UNKNOWN)
    if mode == "onnx":
        import hashlib

        sha = hashlib.sha256(Path(onnx_path).read_bytes()).hexdigest() if onnx_path and Path(onnx_path).is_file() else None
        return describe_source("onnx", preset, onnx_path, sha)
    return describe_source(mode)
