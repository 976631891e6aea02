"""Turn a :class:`DataConfig` into ``Sequence`` objects (synthetic, KITTI or EuRoC).

Kept apart from the loop so the trainer never knows file layouts; synthetic sequences are
generated deterministically from ``synthetic_seed`` (train seeds ``seed + i``, test seeds
``seed + 1000 + i``) so ``dbvio-train`` and ``dbvio-eval`` regenerate the same data.
"""

from __future__ import annotations

from pathlib import Path

from .config import DataConfig

TEST_SEED_OFFSET = 1000


def build_sequences(data: DataConfig, split: str) -> list:
    """The ``split`` ("train" | "test") sequences of ``data``."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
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
    names = data.train_sequences if split == "train" else data.test_sequences
    root = Path(data.root)  # validated non-None for real datasets
    if data.kind == "kitti":
        from dbvio_train.data.kitti import load_kitti

        return [load_kitti(root, name, raw_root=data.raw_root) for name in names]
    from dbvio_train.data.euroc import load_euroc

    return [load_euroc(root / name) for name in names]
