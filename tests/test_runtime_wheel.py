"""The torch-free guarantee: the dbvio-runtime wheel installs and imports without torch.

The wheel is built from packaging/dbvio-runtime, installed with ``--no-deps`` into a fresh
venv that does not see this environment's site-packages; its three declared dependencies
(and their own dependency closure, read from their metadata -- the set ``pip install
dbvio-runtime`` would bring) are made visible through a ``.pth`` file of links.  torch is not
in that closure, so an accidental ``import torch`` in the runtime fails loudly there.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
RUNTIME_DEPS = {"onnxruntime", "numpy", "opencv-python-headless"}


def _dependency_closure(names: set[str]) -> set[str]:
    seen: set[str] = set()
    todo = list(names)
    while todo:
        dist = metadata.distribution(todo.pop())
        key = dist.metadata["Name"].lower()
        if key in seen:
            continue
        seen.add(key)
        for spec in dist.requires or []:
            req = Requirement(spec)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return seen


def _top_level_paths(dist_name: str) -> set[Path]:
    """Files/folders a distribution puts at the top of site-packages (packages, .libs, dist-info)."""
    dist = metadata.distribution(dist_name)
    tops = set()
    for f in dist.files or []:
        part = f.parts[0]
        if part.endswith(".pth") or part == ".." or part == "__pycache__":
            continue
        tops.add(Path(dist.locate_file(part)))
    return {p for p in tops if p.exists()}


@pytest.fixture(scope="module")
def runtime_wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
         str(REPO / "packaging" / "dbvio-runtime")],
        check=True,
    )
    (wheel,) = out.glob("dbvio_runtime-*.whl")
    return wheel


def test_wheel_metadata_requires_only_the_three_runtime_dependencies(runtime_wheel):
    with zipfile.ZipFile(runtime_wheel) as zf:
        meta = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
        requires = [
            Requirement(line.split(":", 1)[1].strip()).name
            for line in zf.read(meta).decode().splitlines()
            if line.startswith("Requires-Dist:")
        ]
        packages = {n.split("/")[0] for n in zf.namelist() if not n.split("/")[0].endswith(".dist-info")}
    assert set(requires) == RUNTIME_DEPS
    assert "torch" not in requires
    assert packages == {"dbvio_runtime"}, packages


@pytest.mark.slow
def test_runtime_imports_in_a_venv_without_torch(runtime_wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False, system_site_packages=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.check_output([py, "-c", "import site; print(site.getsitepackages()[0])"], text=True).strip())

    closure = _dependency_closure(RUNTIME_DEPS)
    assert "torch" not in closure
    links = tmp_path / "deps"
    links.mkdir()
    for name in closure:
        for p in _top_level_paths(name):
            (links / p.name).symlink_to(p)
    (site / "runtime_deps.pth").write_text(str(links) + "\n")
    with zipfile.ZipFile(runtime_wheel) as zf:  # what `pip install --no-deps wheel` does for a pure wheel
        zf.extractall(site)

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
