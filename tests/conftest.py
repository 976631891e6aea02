"""Shared test fixtures: the real reference trajectories beside the repo in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


_NO_SHARED_DATA = (f"reference data folder {SHARED_DATA} is absent (expected ../shared/data beside the repo): "
                   "the tests on real trajectories (EuRoC V1_02, KITTI 00) are SKIPPED")


def pytest_report_header(config) -> str | None:
    return None if SHARED_DATA.is_dir() else f"WARNING: {_NO_SHARED_DATA}"


def pytest_terminal_summary(terminalreporter) -> None:
    if not SHARED_DATA.is_dir():
        terminalreporter.write_sep("!", _NO_SHARED_DATA, yellow=True, bold=True)


@pytest.fixture(scope="session", autouse=True)
def _graph_cache(tmp_path_factory):
    """The runtime's optimised-graph cache lives in the session's tmp folder, not in ~/.cache."""
    import os

    old = os.environ.get("DBVIO_CACHE_DIR")
    os.environ["DBVIO_CACHE_DIR"] = str(tmp_path_factory.mktemp("ort_cache"))
    yield
    if old is None:
        os.environ.pop("DBVIO_CACHE_DIR", None)
    else:
        os.environ["DBVIO_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(_NO_SHARED_DATA)
    return SHARED_DATA


@pytest.fixture(scope="session")
def runtime_wheel(tmp_path_factory) -> Path:
    """The dbvio-runtime wheel, built once per session."""
    from torchfree_venv import build_runtime_wheel

    return build_runtime_wheel(tmp_path_factory.mktemp("wheel"))


@pytest.fixture(scope="session")
def runtime_venv(tmp_path_factory, runtime_wheel) -> tuple[Path, Path]:
    """``(python, site_packages)`` of a venv with the runtime wheel and its dependencies, without torch."""
    from torchfree_venv import make_runtime_venv

    return make_runtime_venv(tmp_path_factory.mktemp("runtime_venv"), runtime_wheel)


@pytest.fixture(scope="session")
def full(tmp_path_factory):
    """``(model, model_dir)``: the tiny random-init model every runtime test shares, exported once."""
    pytest.importorskip("torch")
    from runtime_streams import exported_tiny

    return exported_tiny(tmp_path_factory.mktemp("models"))
