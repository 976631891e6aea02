"""A virtual environment with the dbvio-runtime wheel and its dependencies, and no torch.

The wheel is built from packaging/dbvio-runtime and installed with ``--no-deps`` into a fresh
venv that does not see this environment's site-packages; its three declared dependencies
(and their own dependency closure, read from their metadata -- the set ``pip install
dbvio-runtime`` would bring) are made visible through a ``.pth`` file of links.  torch is not
in that closure, so an accidental ``import torch`` in the runtime fails loudly there.
"""

from __future__ import annotations

import subprocess
import sys
import venv
import zipfile
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[1]
RUNTIME_DEPS = {"onnxruntime", "numpy", "opencv-python-headless"}


def dependency_closure(names: set[str]) -> set[str]:
    """The distributions ``pip install`` of ``names`` brings (their ``Requires-Dist`` closure)."""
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


def build_runtime_wheel(out: Path) -> Path:
    """``pip wheel`` the runtime distribution into ``out``; the wheel's path."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
         str(REPO / "packaging" / "dbvio-runtime")],
        check=True,
    )
    (wheel,) = out.glob("dbvio_runtime-*.whl")
    return wheel


def make_runtime_venv(root: Path, wheel: Path) -> tuple[Path, Path]:
    """``(python, site_packages)`` of a fresh venv holding ``wheel`` and the runtime's dependency closure."""
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False, system_site_packages=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.check_output([py, "-c", "import site; print(site.getsitepackages()[0])"], text=True).strip())
    closure = dependency_closure(RUNTIME_DEPS)
    if "torch" in closure:
        raise RuntimeError(f"the runtime's dependency closure pulls torch: {sorted(closure)}")
    links = root / "deps"
    links.mkdir()
    for name in closure:
        for p in _top_level_paths(name):
            (links / p.name).symlink_to(p)
    (site / "runtime_deps.pth").write_text(str(links) + "\n")
    with zipfile.ZipFile(wheel) as zf:  # what `pip install --no-deps wheel` does for a pure wheel
        zf.extractall(site)
    return py, site
