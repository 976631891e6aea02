"""Build :class:`~dbvio_train.peers.base.PeerInputs` from a sequence: in memory or a EuRoC-layout folder.

Why here and not in each peer: every peer must get the same frames, depth, intrinsics and start
as the learned model and dead reckoning, from one definition.  The held-out folders the demo and
the study write (``write_euroc``: cam0 PNGs, depth0 ``.npy`` metres, imu0, ground truth) are read
with the training loader :func:`~dbvio_train.data.euroc.load_euroc`.  An in-memory stereo sequence
(``make_sequence(stereo_baseline_m=...)``) or a folder with ``cam1`` and no ``depth0`` (the stereo
demo's) gets the runtime's stereo depth (``StereoDepthSource``), the depth ``dbvio-run`` computes
from cam0/cam1.

The initial state is the one dead reckoning gets in the demo (``dbvio_train.demo._dead_reckoning``):
the true camera pose at frame 0 and the body velocity from the first three ground-truth
positions (:func:`dbvio_train.baselines.initial_velocity`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dbvio_runtime.geometry import se3_inverse

from .base import PeerError, PeerInputs


def _camera_and_maps(seq: Any):
    """``(K, (H, W), rgb_map, depth_map)``: the pinhole camera a peer sees and the frame maps into it.

    A distorted camera (real EuRoC) is remapped into its undistorted virtual camera with the
    runtime's :class:`~dbvio_runtime.camera.CameraRemap`, as the network sees it.
    """
    from dbvio_train.data.rig import sequence_camera, training_remap

    h, w = seq.image_size
    cam = sequence_camera(seq)
    if cam.distortion != "none":
        raise PeerError(f"{seq.name}: camera {cam.source} has {cam.distortion} distortion and no pinhole view")
    remap = training_remap(seq, h, w)
    if remap is None:
        return cam.K, (h, w), (lambda im: im), (lambda d: d)
    return cam.scaled(h, w).K, (h, w), remap.frame, remap.depth


def _stereo_depth_loader(seq: Any):
    """The runtime's stereo depth from the left/right pair (``StereoDepthSource``), or None."""
    right = getattr(seq, "load_right_rgb", None)
    T_rl = getattr(seq, "T_right_left", None)
    if right is None or T_rl is None:
        return None
    from dbvio_runtime.stereo import StereoDepthSource

    cam = seq.camera
    src = StereoDepthSource(cam, getattr(seq, "right_camera", cam), T_rl, min_depth_m=1.0)
    return lambda i: src(seq.load_rgb(i), right(i))


def peer_inputs_from_sequence(seq: Any, depth: str = "auto") -> PeerInputs:
    """A :class:`~dbvio_train.data.sequence.Sequence` (synthetic or loaded) as peer inputs.

    ``depth``: ``"auto"`` -- the sequence's own depth (rendered / depth0), else stereo depth when it
    has a right camera, else none; ``"sequence"``, ``"stereo"`` or ``"none"`` to force one.
    """
    from dbvio_train.baselines import initial_velocity

    if depth not in ("auto", "sequence", "stereo", "none"):
        raise PeerError(f"depth must be auto, sequence, stereo or none, got {depth!r}")
    K, size, rgb_map, depth_map = _camera_and_maps(seq)
    loader, source = None, "none"
    if depth in ("auto", "sequence") and seq.has_depth:
        loader, source = (lambda i: depth_map(seq.load_depth(i))), "depth0"
    elif depth in ("auto", "stereo"):
        stereo = _stereo_depth_loader(seq)
        if stereo is not None:
            loader, source = (lambda i: depth_map(stereo(i))), "stereo"
    if depth in ("sequence", "stereo") and loader is None:
        raise PeerError(f"{seq.name}: no {depth} depth")
    T_wb = seq.T_world_cam[:3] @ se3_inverse(seq.T_bc)
    v0 = initial_velocity(seq.times_s[:3], T_wb[:, :3, 3])
    return PeerInputs(name=seq.name, t_s=seq.times_s, K=K, image_size=size, imu=seq.imu, T_body_cam=seq.T_bc,
                      T_world_cam0=seq.T_world_cam[0], v_world0_m_s=v0,
                      rgb=lambda i: rgb_map(seq.load_rgb(i)), depth=loader, depth_source=source)


def load_peer_inputs(sequence_dir: str | Path, depth: str = "auto") -> PeerInputs:
    """Peer inputs of a EuRoC-layout sequence folder (the demo's / study's held-out ``data/<name>``).

    The ground truth for scoring is ``load_euroc(sequence_dir).T_world_cam``; it is not in the inputs.
    """
    from dbvio_train.data.euroc import load_euroc

    return peer_inputs_from_sequence(load_euroc(sequence_dir), depth=depth)
