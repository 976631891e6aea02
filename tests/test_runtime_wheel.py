"""The torch-free guarantee: the dbvio-runtime wheel installs and imports without torch
(see :mod:`torchfree_venv` for how the venv is made)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import pytest
from packaging.requirements import Requirement

from torchfree_venv import RUNTIME_DEPS, dependency_closure


def test_wheel_metadata_requires_only_the_three_runtime_dependencies(runtime_wheel):
    with zipfile.ZipFile(runtime_wheel) as zf:
        meta = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        reqs = [
            Requirement(line.split(":", 1)[1].strip())
            for line in zf.read(meta).decode().splitlines()
            if line.startswith("Requires-Dist:")
        ]
        packages = {n.split("/")[0] for n in zf.namelist() if not n.split("/")[0].endswith(".dist-info")}
    # a plain install brings only these; optional extras (the OpenVINO backend) only when asked for
    requires = [r.name for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]
    extras = {r.name for r in reqs if r.marker is not None and r.marker.evaluate({"extra": "openvino"})}
    assert set(requires) == RUNTIME_DEPS
    assert extras == {"openvino"}
    assert {r.name for r in reqs if r.marker is not None and r.marker.evaluate({"extra": "ros"})} == {"rosbags"}
    assert "torch" not in requires
    assert packages == {"dbvio_runtime"}, packages


@pytest.mark.slow
def test_runtime_imports_in_a_venv_without_torch(runtime_venv, tmp_path):
    assert "torch" not in dependency_closure(RUNTIME_DEPS)
    py, site = runtime_venv

    probe = r"""
import json, sys, time
t0 = time.perf_counter()
import dbvio_runtime
import_s = time.perf_counter() - t0
from dbvio_runtime import geometry, imu, preprocess, errors
try:
    import torch  # noqa: F401
    torch_visible = True
except ImportError:
    torch_visible = False
import onnxruntime, cv2, numpy
print(json.dumps({
    "file": dbvio_runtime.__file__,
    "import_s": import_s,
    "torch_in_modules": "torch" in sys.modules and sys.modules["torch"] is not None,
    "torch_visible": torch_visible,
    "training_in_modules": any(m.split(".")[0] in ("dbvio_train", "export", "onnx") for m in sys.modules),
}))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    res = json.loads(subprocess.check_output([py, "-c", probe], text=True, env=env, cwd=tmp_path))
    assert res["file"].startswith(str(site)), res  # the installed wheel, not the repo checkout
    assert not res["torch_visible"], "torch must be invisible in the runtime venv"
    assert not res["torch_in_modules"]
    assert not res["training_in_modules"]
    assert res["import_s"] < 0.5, res


def test_import_is_fast_and_torch_free_here():
    """In this (training) environment too, importing the runtime loads neither torch nor onnxruntime."""
    code = (
        "import sys, time; t=time.perf_counter(); import dbvio_runtime; "
        "from dbvio_runtime import geometry, imu, preprocess; d=time.perf_counter()-t; "
        "print(d, 'torch' in sys.modules, 'onnxruntime' in sys.modules)"
    )
    out = subprocess.check_output([sys.executable, "-c", code], text=True).split()
    assert float(out[0]) < 0.5
    assert out[1] == "False" and out[2] == "False"
