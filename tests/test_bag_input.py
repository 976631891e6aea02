"""ROS 1 / ROS 2 bags as dbvio-run input: bags written with rosbags' writers from a synthetic sequence
give exactly the trajectory of the same data in EuRoC layout."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")
rosbags = pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from dbvio_runtime.bag_reader import BagSequence, decode_depth, decode_image  # noqa: E402
from dbvio_runtime.cli import main as run_main  # noqa: E402
from dbvio_runtime.errors import DataFormatError  # noqa: E402
from dbvio_runtime.trajectory_io import read_tum  # noqa: E402
from dbvio_train.data.synthetic import make_sequence, write_euroc  # noqa: E402
from test_runtime_rig import _camchain_for, model_dir, train_seq  # noqa: E402,F401  (shared fixtures)


def _msgs(ts, ros1: bool):
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]

    def header(t_ns: int, frame: str):
        stamp = Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
        return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    def image(t_ns, img, enc, frame="cam0"):
        img = np.ascontiguousarray(img)
        h, w = img.shape[:2]
        data = img.view(np.uint8).reshape(-1)
        return T["sensor_msgs/msg/Image"](header=header(t_ns, frame), height=h, width=w, encoding=enc,
                                          is_bigendian=0, step=data.size // h, data=data)

    def compressed(t_ns, rgb):
        import cv2

        ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
        return T["sensor_msgs/msg/CompressedImage"](header=header(t_ns, "cam0"), format="png",
                                                    data=np.frombuffer(buf.tobytes(), np.uint8))

    def imu(t_ns, row):
        V3 = T["geometry_msgs/msg/Vector3"]
        Q = T["geometry_msgs/msg/Quaternion"]
        cov = np.zeros(9)
        return T["sensor_msgs/msg/Imu"](header=header(t_ns, "imu"), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                                        orientation_covariance=cov, angular_velocity=V3(x=row[1], y=row[2], z=row[3]),
                                        angular_velocity_covariance=cov,
                                        linear_acceleration=V3(x=row[4], y=row[5], z=row[6]),
                                        linear_acceleration_covariance=cov)

    return image, compressed, imu


def write_bag(seq, path, ros1: bool, left: str = "rgb8", right: bool = False, depth: bool = True):
    """The sequence as a bag: /cam0/image_raw, /imu0, [/cam1/image_raw], [/depth0] (stamps = header = record time)."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    image, compressed, imu = _msgs(ts, ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9)
        ser = ts.serialize_cdr
    ns = lambda t: int(round(t * 1e9))  # noqa: E731 -- the EuRoC writer's rounding
    msgs = []
    for i, t in enumerate(seq.times_s):
        rgb = seq.load_rgb(i)
        msgs.append(("/cam0/image_raw", ns(t), compressed(ns(t), rgb) if left == "png" else image(ns(t), rgb, "rgb8")))
        if right:
            msgs.append(("/cam1/image_raw", ns(t), image(ns(t), seq.load_right_rgb(i)[:, :, ::-1], "bgr8", "cam1")))
        if depth:
            msgs.append(("/depth0", ns(t), image(ns(t), seq.load_depth(i).astype("<f4"), "32FC1", "cam0")))
    for row in seq.imu:
        msgs.append(("/imu0", ns(row[0]), imu(ns(row[0]), row)))
    msgs.sort(key=lambda m: m[1])
    with writer:
        conns = {}
        for topic, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
            writer.write(conns[topic], t, ser(msg, msg.__msgtype__))
    return path


@pytest.fixture(scope="module")
def stereo_seq():
    return make_sequence("car", seconds=1.0, height=64, width=128, seed=14, stereo_baseline_m=0.5)


def _run(args, out):
    assert run_main([*map(str, args), "--out", str(out), "--quiet", "--threads", "1"]) == 0
    return read_tum(out)


@pytest.mark.parametrize("ros1, left", [(False, "rgb8"), (True, "png")])
def test_bag_with_depth_equals_the_euroc_folder_run(model_dir, stereo_seq, tmp_path, ros1, left):  # noqa: F811
    folder = write_euroc(stereo_seq, tmp_path / "euroc")
    import shutil

    shutil.rmtree(folder / "mav0" / "cam1")  # depth0 only: the default depth source is 'given'
    ref = _run([model_dir, folder], tmp_path / "ref.txt")
    bag = write_bag(stereo_seq, tmp_path / ("seq.bag" if ros1 else "seq_ros2"), ros1, left=left)
    got = _run([model_dir, "--bag", bag, "--image-topic", "/cam0/image_raw", "--imu-topic", "/imu0",
                "--depth-topic", "/depth0"], tmp_path / "bag.txt")
    np.testing.assert_allclose(got.times_s, ref.times_s, atol=1e-9)
    np.testing.assert_allclose(got.T_world_cam, ref.T_world_cam, atol=1e-9)


def test_stereo_bag_with_camchain_equals_the_euroc_folder_run(model_dir, stereo_seq, tmp_path):  # noqa: F811
    chain = tmp_path / "camchain-imucam.yaml"
    chain.write_text(_camchain_for(stereo_seq, 0.0))
    folder = write_euroc(stereo_seq, tmp_path / "euroc")
    ref = _run([model_dir, folder, "--depth", "stereo", "--camchain", chain], tmp_path / "ref.txt")
    bag = write_bag(stereo_seq, tmp_path / "stereo.bag", True, right=True, depth=False)
    got = _run([model_dir, "--bag", bag, "--image-topic", "/cam0/image_raw", "--imu-topic", "/imu0",
                "--right-image-topic", "/cam1/image_raw", "--camchain", chain], tmp_path / "bag.txt")
    np.testing.assert_allclose(got.T_world_cam, ref.T_world_cam, atol=1e-9)


def test_bag_errors(stereo_seq, tmp_path):
    bag = write_bag(stereo_seq, tmp_path / "s.bag", True, depth=False)
    with pytest.raises(DataFormatError, match="no topic '/cam9'"):
        BagSequence(bag, "/cam9", "/imu0")
    with pytest.raises(DataFormatError, match="missing bag"):
        BagSequence(tmp_path / "nope.bag", "/cam0/image_raw", "/imu0")
    with pytest.raises(SystemExit):  # --bag needs both topics
        run_main(["m", "--bag", str(bag), "--image-topic", "/cam0/image_raw", "--out", "o.txt"])
    with pytest.raises(SystemExit):  # a folder and a bag
        run_main(["m", "seq", "--bag", str(bag), "--image-topic", "a", "--imu-topic", "b", "--out", "o.txt"])


def test_decoders():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    image, compressed, _ = _msgs(ts, False)
    rgb = np.random.default_rng(0).integers(0, 255, (12, 20, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_image(image(0, rgb, "rgb8"), None, "t"), rgb)
    np.testing.assert_array_equal(decode_image(image(0, rgb[:, :, ::-1], "bgr8"), None, "t"), rgb)
    np.testing.assert_array_equal(decode_image(image(0, rgb[..., 0], "mono8"), None, "t"), rgb[..., 0])
    np.testing.assert_array_equal(decode_image(compressed(0, rgb), None, "t"), rgb)
    mm = np.array([[0, 1500], [65535, 20]], dtype="<u2").repeat(4, 0).repeat(4, 1)
    np.testing.assert_allclose(decode_depth(image(0, mm, "16UC1"), None, "d"), mm / 1000.0, rtol=1e-6)
    m = np.full((8, 8), 3.25, "<f4")
    np.testing.assert_array_equal(decode_depth(image(0, m, "32FC1"), None, "d"), m)
    with pytest.raises(DataFormatError, match="encoding 'yuv422'"):
        decode_image(image(0, rgb[..., :2].copy(), "yuv422"), None, "t")
    with pytest.raises(DataFormatError, match="16UC1 millimetres"):
        decode_depth(image(0, rgb, "rgb8"), None, "d")
