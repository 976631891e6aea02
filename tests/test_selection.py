"""Per-machine choice of backend and int8 conv form: measured at first load, cached, forcible, verified."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")

from dbvio_runtime import Manifest, Odometer, OdometerOptions  # noqa: E402
from dbvio_runtime.errors import InputError, ManifestError, ModelIntegrityError  # noqa: E402
from dbvio_runtime.selection import Candidate, candidates, openvino_available  # noqa: E402
from runtime_streams import make_stream, run_odometer  # noqa: E402


@pytest.fixture(scope="module")
def lowered_int8(full, tmp_path_factory):
    """The tiny model's int8 folder with its conv layers lowered (thresholds off: its layers are tiny)."""
    import dbvio_export.conv_gemm as cg
    from dbvio_export.quantize import export_int8

    _, root = full
    old = cg.MIN_MACS
    cg.MIN_MACS = 0
    try:
        return export_int8(root, json.loads((root / "manifest.json").read_text()),
                           dest=tmp_path_factory.mktemp("sel") / "int8")
    finally:
        cg.MIN_MACS = old


def _opts(tmp_path, **kw):
    return OdometerOptions(threads=1, graph_cache=str(tmp_path / "cache"), **kw)


def test_a_lowered_graph_carries_its_qlinearconv_form_as_a_verified_variant(lowered_int8):
    import onnx

    m = Manifest.load(lowered_int8)
    rgb = m.graph("rgb_encoder")
    assert [v.name for v in rgb.variants] == ["qlinearconv"]
    m.verify_files()  # the variant's sha256 is checked like every graph's
    ops = {n: {x.op_type for x in onnx.load(str(m.graph_path(rgb.variant(n)))).graph.node}
           for n in ("default", "qlinearconv")}
    assert "MatMulIntegerToFloat" in ops["default"] and "MatMulIntegerToFloat" not in ops["qlinearconv"]
    assert rgb.variant("qlinearconv").inputs == rgb.inputs and rgb.variant("qlinearconv").outputs == rgb.outputs
    with pytest.raises(ManifestError, match="no variant"):
        rgb.variant("fp16")
    # candidates: both forms on onnxruntime (+ OpenVINO when installed); small graphs: one
    labels = [c.label for c in candidates(rgb)]
    assert labels[:2] == ["onnxruntime", "onnxruntime:qlinearconv"]
    assert ("openvino" in labels) == openvino_available()
    assert candidates(m.graph("branch_rot")) == [Candidate("onnxruntime")]
    # the fusion's projection is dynamic int8: OpenVINO is kept out of its automatic trial (verified rule)
    from dbvio_runtime.selection import has_dynamic_int8

    fusion = m.graph("visual_fusion")
    assert has_dynamic_int8(m, fusion) and not has_dynamic_int8(m, rgb)
    assert {c.backend for c in candidates(fusion, dynamic_int8=True)} == {"onnxruntime"}
    assert candidates(fusion, "openvino", dynamic_int8=True)[0].backend == "openvino"  # forcing still works
    assert candidates(rgb, "onnxruntime", "qlinearconv") == [Candidate("onnxruntime", "qlinearconv")]
    assert candidates(rgb, "onnxruntime", "conv_gemm") == [Candidate("onnxruntime")]


def test_first_load_measures_then_the_cache_decides(lowered_int8, tmp_path):
    odo = Odometer.from_dir(lowered_int8, options=_opts(tmp_path, backend="onnxruntime"))
    first = odo.graph_choices["rgb_encoder"]
    assert not first["cached"] and set(first["timings_ms"]) == {"onnxruntime", "onnxruntime:qlinearconv"}
    assert all(v > 0 for v in first["timings_ms"].values())
    best = min(first["timings_ms"], key=first["timings_ms"].get)
    assert Candidate(first["backend"], first["variant"]).label == best  # the fastest measured is kept
    again = Odometer.from_dir(lowered_int8, options=_opts(tmp_path, backend="onnxruntime"))
    second = again.graph_choices["rgb_encoder"]
    assert second["cached"] and (second["backend"], second["variant"]) == (first["backend"], first["variant"])
    # a damaged record is ignored and measured again, never trusted
    for f in (tmp_path / "cache" / "choices").glob("choice-rgb_encoder-*.json"):
        f.write_text("{not json")
    assert not Odometer.from_dir(lowered_int8, options=_opts(tmp_path, backend="onnxruntime")).graph_choices[
        "rgb_encoder"]["cached"]


def test_forced_forms_give_the_same_poses(lowered_int8, tmp_path):
    stream = make_stream(6, seed=8)
    poses = {}
    for form in ("conv_gemm", "qlinearconv"):
        odo = Odometer.from_dir(lowered_int8, options=_opts(tmp_path, backend="onnxruntime", int8_conv=form))
        assert odo.graph_choices["rgb_encoder"]["variant"] == ("default" if form == "conv_gemm" else "qlinearconv")
        poses[form] = np.array([r.pose for r in run_odometer(odo, stream, np.eye(3))])
    # the same quantised arithmetic (tests/test_conv_gemm.py): equal up to rare rounding flips
    assert np.abs(poses["conv_gemm"] - poses["qlinearconv"]).max() <= 1e-4


def test_the_low_memory_profile_runs_onnxruntime_qlinearconv_one_graph_at_a_time(lowered_int8, tmp_path):
    """``OdometerOptions.low_memory()``: the memory-first profile the benchmark soaks and times."""
    lm = OdometerOptions.low_memory(threads=1, graph_cache=str(tmp_path / "cache"), keep_trajectory=False)
    assert (lm.backend, lm.int8_conv, lm.parallel, lm.threads, lm.keep_trajectory) == \
        ("onnxruntime", "qlinearconv", False, 1, False)
    assert OdometerOptions.low_memory(parallel=True).parallel  # an override wins
    with pytest.raises(InputError, match="backend"):
        OdometerOptions.low_memory(backend="tensorrt")  # still validated
    stream = make_stream(6, seed=8)
    odo = Odometer.from_dir(lowered_int8, options=lm)
    assert odo.graph_workers == 1
    assert {c["backend"] for c in odo.graph_choices.values()} == {"onnxruntime"}
    assert odo.graph_choices["rgb_encoder"]["variant"] == "qlinearconv"
    forced = Odometer.from_dir(lowered_int8, options=_opts(tmp_path, backend="onnxruntime", int8_conv="qlinearconv"))
    a = np.array([r.pose for r in run_odometer(odo, stream, np.eye(3))])
    b = np.array([r.pose for r in run_odometer(forced, stream, np.eye(3))])
    assert np.abs(a - b).max() <= 1e-9  # the schedule changes when graphs run, not what they compute


def test_bad_options_and_a_tampered_variant_are_refused(lowered_int8, tmp_path):
    with pytest.raises(InputError, match="backend"):
        OdometerOptions(backend="tensorrt")
    with pytest.raises(InputError, match="int8_conv"):
        OdometerOptions(int8_conv="fp16")
    bad = tmp_path / "bad"
    shutil.copytree(lowered_int8, bad)
    alt = next(bad.glob("rgb_encoder_int8_qlinearconv.onnx"))
    alt.write_bytes(alt.read_bytes() + b"\0")
    with pytest.raises(ModelIntegrityError, match="sha256"):
        Odometer.from_dir(bad, options=_opts(tmp_path, backend="onnxruntime", int8_conv="qlinearconv"))


def test_a_process_whose_graphs_run_on_onnxruntime_never_imports_openvino(lowered_int8, tmp_path):
    """Forced onnxruntime: openvino (~20 MB of libraries) stays unimported, even where it is installed
    (its version still keys the cached choices: package metadata, not an import)."""
    import subprocess
    import sys

    code = ("import sys; from dbvio_runtime import Odometer, OdometerOptions; "
            f"o = Odometer.from_dir({str(lowered_int8)!r}, options=OdometerOptions(threads=1, backend='onnxruntime', "
            f"graph_cache={str(tmp_path / 'cache')!r})); "
            "assert o.graph_choices['rgb_encoder']['backend'] == 'onnxruntime'; "
            "print('openvino' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
    from dbvio_runtime.selection import _versions

    assert ("openvino" in _versions()) == openvino_available()


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed (pip install dbvio-runtime[openvino])")
def test_auto_backend_measures_openvino_too(lowered_int8, tmp_path):
    odo = Odometer.from_dir(lowered_int8, options=_opts(tmp_path))
    rgb = odo.graph_choices["rgb_encoder"]
    tried = set(rgb["timings_ms"]) | set(rgb["skipped"])
    assert {"onnxruntime", "onnxruntime:qlinearconv", "openvino", "openvino:qlinearconv"} <= tried
    fusion = odo.graph_choices["visual_fusion"]
    assert fusion["backend"] == "onnxruntime" and not any(k.startswith("openvino") for k in fusion["timings_ms"])
    assert odo.providers["rgb_encoder"] == (("OpenVINO CPU",) if rgb["backend"] == "openvino"
                                            else odo.providers["rgb_encoder"])
    res = run_odometer(odo, make_stream(5, seed=3), np.eye(3))
    assert all(np.all(np.isfinite(r.pose)) for r in res)


def test_dbvio_run_forces_backend_and_int8_form(lowered_int8, tmp_path):
    """``dbvio-run --backend / --int8-conv`` reach the odometer's options (the same trajectory either form)."""
    from dbvio_runtime.cli import main as run_main
    from dbvio_runtime.cli import run_sequence
    from dbvio_runtime.trajectory_io import read_tum
    from dbvio_train.data.synthetic import make_sequence, write_euroc

    m = Manifest.load(lowered_int8)
    seq = make_sequence("car", seconds=1.0, height=m.input_height, width=m.input_width, seed=5)
    write_euroc(seq, tmp_path / "seq")
    trajs = {}
    for form in ("conv_gemm", "qlinearconv"):
        out = tmp_path / f"{form}.tum"
        assert run_main([str(lowered_int8), str(tmp_path / "seq"), "--out", str(out), "--quiet", "--threads", "1",
                         "--backend", "onnxruntime", "--int8-conv", form]) == 0
        trajs[form] = read_tum(out).T_world_cam
    assert len(trajs["conv_gemm"]) == len(seq)
    assert np.abs(trajs["conv_gemm"] - trajs["qlinearconv"]).max() <= 1e-4
    odo = run_sequence(lowered_int8, tmp_path / "seq", threads=1, quiet=True, backend="onnxruntime",
                       int8_conv="qlinearconv")
    assert odo.options.backend == "onnxruntime" and odo.graph_choices["rgb_encoder"]["variant"] == "qlinearconv"
    # --low-memory: the memory-first profile, which sets both; a forced backend beside it is refused
    lm = tmp_path / "low_memory.tum"
    assert run_main([str(lowered_int8), str(tmp_path / "seq"), "--out", str(lm), "--quiet", "--threads", "1",
                     "--low-memory"]) == 0
    assert np.abs(read_tum(lm).T_world_cam - trajs["qlinearconv"]).max() <= 1e-9
    odo = run_sequence(lowered_int8, tmp_path / "seq", threads=1, quiet=True, low_memory=True)
    assert (odo.options.backend, odo.options.int8_conv, odo.options.parallel) == ("onnxruntime", "qlinearconv", False)
    assert run_main([str(lowered_int8), str(tmp_path / "seq"), "--out", str(lm), "--quiet", "--low-memory",
                     "--backend", "openvino"]) == 2


class _FakeSession:
    """Stands in for a candidate's session in the trial tests: counts how many are alive at once."""

    alive = 0
    most_alive = 0
    shrunk: list[str] = []

    def __init__(self, cand):
        self.cand = cand
        _FakeSession.alive += 1
        _FakeSession.most_alive = max(_FakeSession.most_alive, _FakeSession.alive)

    def __del__(self):
        _FakeSession.alive -= 1

    def run_and_shrink_arena(self, feeds):
        _FakeSession.shrunk.append(self.cand.label)
        return {}


def _fake_trial(monkeypatch, ms_by_label, **opts):
    """``open_chosen`` over fake candidates timed ``ms_by_label``; returns ``(session, choice, opened)``."""
    import weakref
    from types import SimpleNamespace

    from dbvio_runtime import selection

    cands = [Candidate(*label.split(":")) if ":" in label else Candidate(label) for label in ms_by_label]
    opened, refs = [], []

    def open_candidate(manifest, spec, cand, threads, opts):
        s = _FakeSession(cand)
        opened.append(cand)
        refs.append(weakref.ref(s))
        return s

    monkeypatch.setattr(selection, "candidates", lambda *a, **k: cands)
    monkeypatch.setattr(selection, "has_dynamic_int8", lambda *a: False)
    monkeypatch.setattr(selection, "open_candidate", open_candidate)
    monkeypatch.setattr(selection, "trial_inputs", lambda spec: {})
    monkeypatch.setattr(selection, "time_session", lambda s, feeds: ms_by_label[s.cand.label])
    _FakeSession.alive = _FakeSession.most_alive = 0
    _FakeSession.shrunk = []
    spec = SimpleNamespace(name="rgb_encoder", sha256="0" * 64, variants=())
    session, choice = selection.open_chosen(None, spec, 1, OdometerOptions(threads=1, graph_cache=None, **opts))
    assert [r() for r in refs].count(None) == len(refs) - 1  # the chosen one alone survives the trial
    return session, choice, opened


@pytest.mark.parametrize("winner", ["onnxruntime", "openvino:qlinearconv"])
def test_the_trial_releases_every_candidate_but_the_chosen(monkeypatch, winner):
    ms = {"onnxruntime": 9.0, "onnxruntime:qlinearconv": 7.0, "openvino": 8.0, "openvino:qlinearconv": 6.0}
    ms[winner] = 1.0
    session, choice, opened = _fake_trial(monkeypatch, ms)
    assert choice.chosen.label == winner and session.cand == choice.chosen and choice.timings_ms == ms
    assert _FakeSession.most_alive == 1  # never two candidates' weights and activations at once
    # the last candidate timed is kept when it wins; an earlier winner is built again once
    trial = [Candidate(*k.split(":")) for k in ms]
    assert opened == trial + ([] if choice.chosen == trial[-1] else [choice.chosen])
    # every onnxruntime candidate gave its activations back to the shared arena once timed
    assert _FakeSession.shrunk == ["onnxruntime", "onnxruntime:qlinearconv"]


def test_the_trial_shrinks_no_arena_when_there_is_none(monkeypatch):
    ms = {"onnxruntime": 2.0, "onnxruntime:qlinearconv": 1.0}
    session, choice, opened = _fake_trial(monkeypatch, ms, memory_arena="off")
    assert choice.chosen.label == "onnxruntime:qlinearconv" and opened == [Candidate(*k.split(":")) for k in ms]
    assert _FakeSession.shrunk == []


def test_release_freed_heap_only_where_glibc_has_malloc_trim(monkeypatch):
    import platform
    import sys

    from dbvio_runtime.selection import release_freed_heap

    assert release_freed_heap() == (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc")
    monkeypatch.setattr(sys, "platform", "darwin")
    assert release_freed_heap() is False


def test_run_and_shrink_arena_is_a_plain_run_on_the_shared_arena():
    from onnx import TensorProto, helper

    from dbvio_runtime.manifest import GraphSpec, TensorSpec
    from dbvio_runtime.sessions import GraphSession

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 4096])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 4096])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    spec = GraphSpec("g", "g.onnx", "0" * 64, 17, (TensorSpec("x", ("batch", 4096)),),
                     (TensorSpec("y", ("batch", 4096)),))
    session = GraphSession(spec, model.SerializeToString(), OdometerOptions(threads=1))
    env = {"x": np.random.default_rng(0).standard_normal((64, 4096)).astype(np.float32)}
    shrunk = session.run_and_shrink_arena(env)
    assert list(shrunk) == ["y"] and np.array_equal(shrunk["y"], np.maximum(env["x"], 0))
    assert np.array_equal(session.run(env)["y"], shrunk["y"])  # the session runs on after its arena shrank
    assert np.array_equal(GraphSession(spec, model.SerializeToString(), OdometerOptions(
        threads=1, memory_arena="session")).run_and_shrink_arena(env)["y"], shrunk["y"])


def _mix_setup(monkeypatch, tmp_path, step_ms, cached=False, backend="auto"):
    """``check_backend_mix`` over fake sessions: rgb_encoder chose OpenVINO in its own trial."""
    from types import SimpleNamespace

    from dbvio_runtime import selection
    from dbvio_runtime.selection import Choice

    calls = []
    spec = SimpleNamespace(name="rgb_encoder", sha256="0" * 64, variants=())
    manifest = SimpleNamespace(graph=lambda n: spec)
    monkeypatch.setattr(selection, "open_candidate", lambda m, s, cand, threads, opts: _FakeSession(cand))
    monkeypatch.setattr(selection, "time_steps", lambda m, sets, opts: calls.append(len(sets)) or list(step_ms))
    ov = _FakeSession(Candidate("openvino"))
    sessions = {"rgb_encoder": ov, "branch_rot": _FakeSession(Candidate("onnxruntime"))}
    choices = {"rgb_encoder": Choice("rgb_encoder", Candidate("openvino"), {"onnxruntime": 0.8, "openvino": 0.6}, {},
                                     cached, best_onnxruntime=None if cached else Candidate("onnxruntime"),
                                     cache_key=None if cached else "k" * 64),
               "branch_rot": Choice("branch_rot", Candidate("onnxruntime"), {}, {}, False)}
    opts = OdometerOptions(threads=2, graph_cache=str(tmp_path / "cache"), backend=backend)
    selection.check_backend_mix(manifest, sessions, choices, {"rgb_encoder": 1, "branch_rot": 1}, opts)
    return sessions, choices, calls, ov


def test_a_whole_step_decides_an_openvino_choice_against_onnxruntime(monkeypatch, tmp_path):
    """The small demo model's case: OpenVINO won each encoder's own trial, the step ran slower with it."""
    sessions, choices, calls, ov = _mix_setup(monkeypatch, tmp_path, (5.4, 4.8))
    assert calls == [2]  # both sets of sessions timed in one trial
    rgb = choices["rgb_encoder"]
    assert rgb.chosen == Candidate("onnxruntime") and sessions["rgb_encoder"] is not ov
    assert sessions["rgb_encoder"].cand == Candidate("onnxruntime")
    assert rgb.step_trial_ms == {"with_openvino": 5.4, "onnxruntime": 4.8}
    assert rgb.to_dict()["step_trial_ms"] == rgb.step_trial_ms and rgb.timings_ms["openvino"] == 0.6
    assert choices["branch_rot"].step_trial_ms is None  # graphs on onnxruntime are not touched
    (rec,) = [json.loads(f.read_text()) for f in (tmp_path / "cache" / "choices").glob("choice-rgb_encoder-*.json")]
    assert rec["backend"] == "onnxruntime" and rec["step_trial_ms"] == rgb.step_trial_ms  # the next load reads it


def test_the_step_keeps_openvino_where_it_wins_the_step_too(monkeypatch, tmp_path):
    sessions, choices, calls, ov = _mix_setup(monkeypatch, tmp_path, (4.0, 4.8))
    assert choices["rgb_encoder"].chosen == Candidate("openvino") and sessions["rgb_encoder"] is ov
    assert choices["rgb_encoder"].step_trial_ms == {"with_openvino": 4.0, "onnxruntime": 4.8}


@pytest.mark.parametrize("case", ["cached", "forced"])
def test_no_step_trial_for_a_cached_or_forced_choice(monkeypatch, tmp_path, case):
    sessions, choices, calls, ov = _mix_setup(monkeypatch, tmp_path, (9.0, 1.0), cached=case == "cached",
                                              backend="openvino" if case == "forced" else "auto")
    assert calls == [] and sessions["rgb_encoder"] is ov and choices["rgb_encoder"].step_trial_ms is None


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed (pip install dbvio-runtime[openvino])")
def test_time_steps_runs_real_steps_over_both_backends(lowered_int8, tmp_path):
    """The step trial on a real manifest: whole steps over both sets of sessions, as the odometer runs them."""
    from dbvio_runtime import selection

    opts = _opts(tmp_path, backend="onnxruntime")
    m = Manifest.load(lowered_int8)
    ort = selection.load_sessions(m, opts)
    mixed = dict(ort, rgb_encoder=selection.open_candidate(m, m.graph("rgb_encoder"), Candidate("openvino"), 1, opts))
    ms = selection.time_steps(m, (mixed, ort), opts)
    assert len(ms) == 2 and all(np.isfinite(ms)) and min(ms) > 0
