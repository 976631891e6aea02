"""Re-record the default world's fingerprints that ``tests/test_demo.py`` compares against.

    OPENBLAS_CORETYPE=SkylakeX python tests/data/make_world_fingerprints.py

Run it only when a change to the default world is intended, and say so in the commit.  The
recorded files were made with OpenBLAS's SkylakeX kernels, whose data match the SHA-256
``dataset_digest`` recorded before ``--world`` existed (car ``421a0ef7...``, mav ``841ad441...``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dbvio_train import demo
from dbvio_train.demo_world import dataset_digest, world_fingerprint

HERE = Path(__file__).resolve().parent


def main() -> None:
    for preset in ("car", "mav"):
        train, test = demo.make_datasets(demo.PLANS[(preset, True)], 0, progress=False, world="default")
        np.savez_compressed(HERE / f"default_world_quick_{preset}.npz", **world_fingerprint(train + test))
        print(preset, dataset_digest(train + test))


if __name__ == "__main__":
    main()
