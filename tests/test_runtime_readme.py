"""The README's embedding example runs as written (on a tiny exported model)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from runtime_streams import make_stream  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_embedding_example_runs(full, tmp_path, monkeypatch):
    from dbvio_runtime.trajectory_io import read_tum

    text = README.read_text()
    section = text[text.index("## Embedding the runtime"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    stream = make_stream(12, seed=31)

    def sensor_stream():
        for i in range(len(stream.frames)):
            yield stream.frames[i], stream.blocks[i], float(stream.frame_times_s[i]), stream.depths[i]

    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(README), "exec"), {"MODEL_DIR": full[1], "sensor_stream": sensor_stream})
    traj = read_tum(tmp_path / "trajectory.txt")
    np.testing.assert_allclose(traj.times_s, stream.frame_times_s, atol=1e-9)
    assert np.all(np.isfinite(traj.T_world_cam))
