"""Bags written with rosbags' own writers, read back through the rosbag loader."""

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.datasets import detect_format, open_sequence

import cv2

W, H = 48, 32
FX, CX, CY, BASELINE = 40.0, 23.5, 15.5, 0.12


def image_at(i, channel_shift=0):
    rng = np.random.default_rng(i + 1000 * channel_shift)
    return rng.integers(0, 255, (H, W), dtype=np.uint8)


class BagWriter:
    """Writes ROS 1 or ROS 2 bags of Image / CompressedImage / CameraInfo messages."""

    def __init__(self, path, ros1):
        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1:
            from rosbags.rosbag1 import Writer
            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import Writer
            self.writer = Writer(path, version=9)
        self.writer.open()
        self.connections = {}

    def header(self, stamp_ns):
        T = self.store.types
        time = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=time, frame_id="cam")
        return T["std_msgs/msg/Header"](stamp=time, frame_id="cam")

    def write(self, topic, msgtype, msg, log_ns):
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        data = self.store.serialize_ros1(msg, msgtype) if self.ros1 else self.store.serialize_cdr(msg, msgtype)
        self.writer.write(self.connections[topic], log_ns, data)

    def image(self, topic, stamp_ns, array, encoding, log_ns=None):
        channels = 1 if array.ndim == 2 else array.shape[2]
        msg = self.store.types["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns), height=array.shape[0], width=array.shape[1], encoding=encoding,
            is_bigendian=0, step=array.shape[1] * channels * array.dtype.itemsize,
            data=np.frombuffer(array.tobytes(), np.uint8))
        self.write(topic, "sensor_msgs/msg/Image", msg, log_ns or stamp_ns + 1000)

    def compressed(self, topic, stamp_ns, array):
        ok, png = cv2.imencode(".png", array)
        msg = self.store.types["sensor_msgs/msg/CompressedImage"](header=self.header(stamp_ns), format="png",
                                                                   data=png.reshape(-1))
        self.write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns + 2000)

    def camera_info(self, topic, stamp_ns, tx=0.0, D=(0.0, 0.0, 0.0, 0.0, 0.0)):
        K = np.array([FX, 0, CX, 0, FX, CY, 0, 0, 1], dtype=np.float64)
        P = np.array([FX, 0, CX, tx, 0, FX, CY, 0, 0, 0, 1, 0], dtype=np.float64)
        fields = dict(header=self.header(stamp_ns), height=H, width=W, distortion_model="plumb_bob",
                      binning_x=0, binning_y=0,
                      roi=self.store.types["sensor_msgs/msg/RegionOfInterest"](
                          x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        fields.update(zip(names, (np.array(D, dtype=np.float64), K, np.eye(3).reshape(-1), P)))
        self.write(topic, "sensor_msgs/msg/CameraInfo", self.store.types["sensor_msgs/msg/CameraInfo"](**fields),
                   stamp_ns)

    def close(self):
        self.writer.close()


STAMPS = [1_700_000_000_000_000_000 + i * 50_000_000 + (i % 3) * 17 for i in range(8)]


def bag_path(tmp_path, ros1):
    return tmp_path / ("cam.bag" if ros1 else "cam_ros2")


@pytest.mark.parametrize("ros1", [False, True])
def test_mono_round_trip_with_yaml_calibration(tmp_path, ros1):
    path = bag_path(tmp_path, ros1)
    bag = BagWriter(path, ros1)
    for i, t in enumerate(STAMPS):
        bag.image("/camera/image_raw", t, image_at(i), "mono8")
    bag.close()
    (tmp_path / "calib.yaml").write_text(f"fx: {FX}\nfy: {FX}\ncx: {CX}\ncy: {CY}\n")
    assert detect_format(path) == "rosbag"
    seq = open_sequence(path, calibration=tmp_path / "calib.yaml")
    assert len(seq) == len(STAMPS)
    np.testing.assert_array_equal(seq.timestamps, np.array(STAMPS) * 1e-9)
    for i in (0, 1, 2, 7, 3, 4):  # in order, then a seek back, then in order again
        np.testing.assert_array_equal(seq[i].left, image_at(i))


@pytest.mark.parametrize("ros1", [False, True])
def test_stereo_round_trip_with_camera_info(tmp_path, ros1):
    path = bag_path(tmp_path, ros1)
    bag = BagWriter(path, ros1)
    bag.camera_info("/stereo/left/camera_info", STAMPS[0])
    bag.camera_info("/stereo/right/camera_info", STAMPS[0], tx=-FX * BASELINE)
    for i, t in enumerate(STAMPS):
        colour = np.dstack([image_at(i)] * 3)
        bag.image("/stereo/left/image_rect", t, colour, "rgb8")
        bag.compressed("/stereo/right/image_rect", t, image_at(i, 1))
    bag.close()
    with pytest.raises(DatasetError, match="2 image topics .* left_topic option"):
        open_sequence(path)
    seq = open_sequence(path, left_topic="/stereo/left/image_rect", right_topic="/stereo/right/image_rect")
    cal = seq.calibration
    assert (cal.fx, cal.cx, cal.cy, cal.width, cal.height) == (FX, CX, CY, W, H)
    assert cal.baseline_m == pytest.approx(BASELINE)
    np.testing.assert_array_equal(seq.timestamps, np.array(STAMPS) * 1e-9)
    for i in (5, 0, 1):
        frame = seq[i]
        np.testing.assert_array_equal(frame.left, image_at(i))
        np.testing.assert_array_equal(frame.right, image_at(i, 1))


def test_rgbd_round_trip_and_pairing(tmp_path):
    path = bag_path(tmp_path, False)
    bag = BagWriter(path, False)
    bag.camera_info("/cam/camera_info", STAMPS[0])
    for i, t in enumerate(STAMPS):
        bag.image("/cam/image_raw", t, image_at(i), "mono8")
        if i != 4:  # one colour frame without depth
            depth = np.full((H, W), 1000 + 100 * i, np.uint16)
            bag.image("/cam/depth", t + 3_000_000, depth, "16UC1")
    bag.close()
    seq = open_sequence(path, left_topic="/cam/image_raw", depth_topic="/cam/depth")
    assert len(seq) == len(STAMPS) - 1 and seq.calibration.depth_scale == 1000
    frame = seq[4]  # the fifth frame read is source frame 5
    assert frame.timestamp == pytest.approx(STAMPS[5] * 1e-9)
    assert frame.depth_m.dtype == np.float32 and np.all(frame.depth_m == pytest.approx(1.5))


def test_rosbag_bad_input(tmp_path):
    path = bag_path(tmp_path, False)
    bag = BagWriter(path, False)
    for i, t in enumerate([STAMPS[0], STAMPS[2], STAMPS[1]]):
        bag.image("/camera/image_raw", t, image_at(i), "mono8", log_ns=STAMPS[i])
    bag.image("/other/image_raw", STAMPS[0] + 5_000_000, np.zeros((H, W + 2), np.uint8), "mono8")
    bag.close()
    with pytest.raises(CalibrationError, match="no calibration"):
        open_sequence(path, left_topic="/other/image_raw")
    (tmp_path / "c.yaml").write_text(f"fx: {FX}\nfy: {FX}\ncx: {CX}\ncy: {CY}\n")
    with pytest.raises(DatasetError, match=r"/camera/image_raw header stamps: timestamp of frame 2 .* goes backwards"):
        open_sequence(path, left_topic="/camera/image_raw", calibration=tmp_path / "c.yaml")
    with pytest.raises(DatasetError, match="no image topic '/nope'"):
        open_sequence(path, left_topic="/nope")
    with pytest.raises(DatasetError, match="no right image within"):
        open_sequence(path, left_topic="/camera/image_raw", right_topic="/other/image_raw",
                      calibration=tmp_path / "c.yaml")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(64))
    with pytest.raises(DatasetError, match="junk.bag: cannot open as a ROS 1 or ROS 2 bag"):
        open_sequence(junk)


def test_raw_images_are_rectified_with_camera_info(tmp_path):
    """Dots drawn through a distorted camera land where the CameraInfo's P projects them."""
    K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
    D = (-0.6, 0.2, 0.0, 0.0, 0.0)
    pts = np.array([[x, y, 1.0] for x in (-0.4, 0.0, 0.4) for y in (-0.25, 0.0, 0.25)])
    proj, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(D))
    raw = np.zeros((H, W), np.uint8)
    for u, v in proj.reshape(-1, 2):
        raw[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2] = 255
    path = bag_path(tmp_path, True)
    bag = BagWriter(path, True)
    bag.camera_info("/cam/camera_info", STAMPS[0], D=D)
    bag.image("/cam/image_raw", STAMPS[0], raw, "mono8")
    bag.close()
    seq = open_sequence(path)
    assert seq.calibration.distortion == () and seq.calibration.fx == FX
    expected = pts[:, :2] * FX + [CX, CY]

    def worst_error(image):
        _, _, _, centroids = cv2.connectedComponentsWithStats((image > 60).astype(np.uint8))
        return max(np.min(np.linalg.norm(centroids[1:] - e, axis=1)) for e in expected)

    assert worst_error(seq[0].left) < 1.0
    assert worst_error(raw) > 1.5  # the raw dots are off: the check above can fail
    unrectified = open_sequence(path, undistort=False)
    assert unrectified.calibration.distortion == D


def test_stereo_sizes_differ(tmp_path):
    path = bag_path(tmp_path, False)
    bag = BagWriter(path, False)
    bag.camera_info("/l/camera_info", STAMPS[0])
    bag.camera_info("/r/camera_info", STAMPS[0], tx=-FX * BASELINE)
    bag.image("/l/image_rect", STAMPS[0], image_at(0), "mono8")
    bag.image("/r/image_rect", STAMPS[0], np.zeros((H, W - 8), np.uint8), "mono8")
    bag.close()
    with pytest.raises(DatasetError, match=f"/r/image_rect images are {W - 8}x{H} but /l/image_rect images are"):
        open_sequence(path, left_topic="/l/image_rect", right_topic="/r/image_rect")
