"""The optimised-graph cache: built once, loaded after, identical outputs, never trusts a bad entry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("torch")

from dbvio_runtime import Odometer, OdometerOptions  # noqa: E402
from dbvio_runtime.manifest import Manifest  # noqa: E402
from dbvio_runtime.ort_cache import OptimizedGraphCache, cache_key  # noqa: E402
from runtime_streams import make_stream, run_odometer  # noqa: E402

R0 = np.eye(3)


def _poses(odo, stream):
    return np.array([np.r_[r.rotvec, r.trans] for r in run_odometer(odo, stream, R0)])


def test_cache_is_built_once_and_gives_the_same_outputs(full, tmp_path, monkeypatch):
    stream = make_stream(12, seed=3)
    opts = OdometerOptions(threads=1, parallel=False)
    ref = _poses(Odometer.from_dir(full[1], options=dataclasses.replace(opts, graph_cache=None)), stream)
    cold = _poses(Odometer.from_dir(full[1], options=dataclasses.replace(opts, graph_cache=tmp_path)), stream)
    n = len(Manifest.load(full[1]).graphs)
    assert len(list(tmp_path.glob("*.onnx"))) == n and len(list(tmp_path.glob("*.json"))) == n
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind

    def no_build(*a, **k):
        raise AssertionError("a valid cache entry was rebuilt")

    monkeypatch.setattr(OptimizedGraphCache, "build", no_build)
    warm = _poses(Odometer.from_dir(full[1], options=dataclasses.replace(opts, graph_cache=tmp_path)), stream)
    np.testing.assert_allclose(cold, ref, atol=1e-6)
    np.testing.assert_array_equal(warm, cold)
    assert ref[1:].std(axis=0).min() > 1e-4


def test_a_corrupted_entry_is_rebuilt_not_loaded(full, tmp_path):
    m = Manifest.load(full[1])
    spec = m.graph("visual_fusion")
    cache = OptimizedGraphCache(tmp_path)
    opts = OdometerOptions(threads=1, parallel=False, graph_cache=tmp_path)
    Odometer.from_dir(full[1], options=opts)
    entry = cache.lookup(spec, ("CPUExecutionProvider",))
    assert entry is not None
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0xFF
    entry.write_bytes(bytes(data))
    assert cache.lookup(spec, ("CPUExecutionProvider",)) is None
    Odometer.from_dir(full[1], options=opts)  # rebuilds it
    assert cache.lookup(spec, ("CPUExecutionProvider",)) == entry


def test_an_unwritable_cache_warns_and_loads_anyway(full, tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    with pytest.warns(RuntimeWarning, match="cache"):
        odo = Odometer.from_dir(full[1], options=OdometerOptions(threads=1, graph_cache=blocker / "sub"))
    assert _poses(odo, make_stream(4, seed=1)).shape == (4, 6)


def test_key_depends_on_the_source_graph_and_providers(full):
    m = Manifest.load(full[1])
    a, b = m.graph("rgb_encoder"), m.graph("depth_encoder")
    cpu = ("CPUExecutionProvider",)
    assert cache_key(a, cpu) == cache_key(a, cpu)
    assert cache_key(a, cpu) != cache_key(dataclasses.replace(a, sha256=b.sha256), cpu)
    assert cache_key(a, cpu) != cache_key(a, ("OtherProvider", *cpu))
    with pytest.raises(Exception, match="graph_cache"):
        OdometerOptions(graph_cache=3)
