"""dbvio training data: one `Sequence` abstraction for every source, and training windows.

Public API
----------
* :class:`~dbvio_train.data.sequence.Sequence` -- ``name, times_s (N,), T_world_cam (N,4,4),
  imu (M,7), T_bc, R_bc, K, image_size, load_rgb(i), load_depth(i), initial_attitude,
  imu_windows(k) (N-1,k+1,7), age_phi(k) (N-1,k+1,3), relative_pose_labels() (N-1,6)``.
* :class:`~dbvio_train.data.windows.VioWindowDataset` -- torch Dataset of dicts
  ``rgb (L,3,H,W), depth (L,1,H,W), imu (L-1,k+1,6), phi (L-1,k+1,3), rel_pose (L-1,6),
  T_start_cam (L,4,4)`` (float32).
* :func:`~dbvio_train.data.synthetic.make_sequence` (presets ``car, mav, kitti_replay,
  euroc_replay``), :func:`~dbvio_train.data.synthetic.write_euroc`, CLI ``dbvio-synth``.
* :func:`~dbvio_train.data.euroc.load_euroc`, :func:`~dbvio_train.data.kitti.load_kitti` -- real loaders.
"""

from .sequence import Sequence

__all__ = ["Sequence", "VioWindowDataset"]


def __getattr__(name: str):  # keep `import dbvio_train.data` free of torch until needed
    if name == "VioWindowDataset":
        from .windows import VioWindowDataset

        return VioWindowDataset
    raise AttributeError(name)
