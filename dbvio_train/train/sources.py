"""Turn a :class:`DataConfig` into ``Sequence`` objects (synthetic, KITTI or EuRoC).

Kept apart from the loop so the trainer never knows file layouts; synthetic sequences are
generated deterministically from ``synthetic_seed`` (train seeds ``seed + i``, test seeds
``seed + 1000 + i``) so ``dbvio-train`` and ``dbvio-eval`` regenerate the same data.
"""

from __future__ import annotations

from pathlib import Path

from .config import DataConfig

TEST_SEED_OFFSET = 1000


def build_sequences(data: DataConfig, split: str, min_frames: int = 2) -> list:
    """The ``split`` ("train" | "test" | "val") sequences of ``data``.

    Real sequences come back cut into their valid segments (gaps in the IMU or ground truth,
    truncated records: :func:`~dbvio_train.data.sequence.split_segments`); segments shorter than
    ``min_frames`` (the training window) are dropped with the rest of the report.
    ``val``: ``data.val_sequences``, else the test sequences.
    """
    if split not in ("train", "test", "val"):
        raise ValueError(f"split must be 'train', 'test' or 'val', got {split!r}")
    if split == "val":
        if data.kind == "synthetic" or data.val_sequences is None:
            split = "test"
        else:
            from dataclasses import replace

            return build_sequences(replace(data, test_sequences=data.val_sequences), "test", min_frames)
    if data.kind == "synthetic":
        from dbvio_train.data.synthetic import make_sequence

        n = data.synthetic_num_train if split == "train" else data.synthetic_num_test
        offset = 0 if split == "train" else TEST_SEED_OFFSET
        return [
            make_sequence(
                preset=data.synthetic_preset,
                seconds=data.synthetic_seconds,
                height=data.synthetic_height,
                width=data.synthetic_width,
                seed=data.synthetic_seed + offset + i,
            )
            for i in range(n)
        ]
    from dbvio_train.data.sequence import split_segments

    names = data.train_sequences if split == "train" else data.test_sequences
    root = Path(data.root)  # validated non-None for real datasets
    if data.kind == "kitti":
        from dbvio_train.data.kitti import load_kitti

        seqs = [load_kitti(root, name, raw_root=data.raw_root, clock_offset_s=data.kitti_clock_offset_s)
                for name in names]
    else:
        from dbvio_train.data.euroc import load_euroc

        seqs = [load_euroc(root / name, undistort=data.undistort) for name in names]
    return [seg for s in seqs for seg in split_segments(s, min_frames)]
