"""ROS 1 `.bag` files and ROS 2 bag folders, read with the `rosbags` package (AnyReader).

Images: `sensor_msgs/Image` (mono8, bgr8, rgb8, bgra8, rgba8; depth 16UC1 in mm, 32FC1 in m)
and `sensor_msgs/CompressedImage` (jpeg/png, and `compressedDepth` png). One topic per camera:
`left_topic`, `right_topic` (stereo), `depth_topic` (RGB-D); with no topic given and exactly one
image topic in the bag, that one is used (mono).

Calibration: the `sensor_msgs/CameraInfo` on the camera's namespace (`/cam/image_raw` ->
`/cam/camera_info`), first message. Images on a topic whose name contains `rect` are taken as
rectified already (intrinsics from P); otherwise, when D is not zero, they are rectified as ROS's
image_proc does (K, D, R -> P), once-computed maps, one remap per frame. The stereo baseline is
`(P_left[0,3] - P_right[0,3]) / P_right[0,0]`. Without CameraInfo, the calibration YAML
(`calibration=` option, or `<bag>.yaml` beside it) describes the left camera (mono or RGB-D only).
Depth images are taken as registered pixel for pixel to the left camera's raw images (they are
remapped with it, by nearest neighbour).

Frame times are the message header stamps; right and depth images are paired to the left ones
by nearest stamp within `stereo_tolerance` / `depth_tolerance` s. Opening the bag makes one pass
over the image topics to index message times (nothing is kept but the times); a frame is then
read by seeking the reader to its message's log time, and reading in order continues the open
stream instead of seeking.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from keyplaces.core.errors import CalibrationError, DatasetError
from keyplaces.core.sequence import Sequence, check_timestamps
from keyplaces.core.types import Calibration, Frame
from keyplaces.datasets.association import associate_nearest
from keyplaces.datasets.calibration_file import (find_calibration, mono_calibration, read_calibration_yaml,
                                                 recorded_camera)
from keyplaces.datasets.rectify import Rectifier
from keyplaces.datasets.registry import register

log = logging.getLogger(__name__)

IMAGE_TYPES = {"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
COLOUR_CODES = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY,
                "rgba8": cv2.COLOR_RGBA2GRAY}
RAW_LAYOUT = {"mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "bgr8": (np.uint8, 3), "rgb8": (np.uint8, 3),
              "bgra8": (np.uint8, 4), "rgba8": (np.uint8, 4), "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1),
              "32FC1": (np.float32, 1)}
DEPTH_SCALES = {"16UC1": 1000.0, "mono16": 1000.0, "32FC1": 1.0}


def detect(path: Path) -> bool:
    if path.is_file():
        return path.suffix == ".bag" or (path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file())
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _bag_path(path: Path) -> Path:
    return path.parent if path.is_file() and path.suffix in (".db3", ".mcap") else path


def _field(msg, *names):
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(names[0])


def _stamp_ns(msg) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(_field(stamp, "nanosec", "nsec"))


def decode_image(msg, msgtype: str, where: str) -> tuple[np.ndarray, str]:
    """An Image or CompressedImage message -> (array, encoding). Colour becomes (H, W) uint8 gray;
    depth stays (H, W) uint16 or float32. `where` names topic and message in errors."""
    if msgtype == "sensor_msgs/msg/CompressedImage":
        fmt = msg.format.lower()
        data = np.asarray(msg.data, dtype=np.uint8)
        if "compresseddepth" in fmt:
            data = data[12:]  # compressed_depth_image_transport puts a 12-byte config header first
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if image is None:
            raise DatasetError(f"{where}: compressed image ({msg.format!r}) cannot be decoded")
        if image.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            return cv2.cvtColor(image, code), "mono8"
        encoding = {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "16UC1"}.get(image.dtype)
        if encoding is None:
            raise DatasetError(f"{where}: compressed image of {image.dtype}; expected 8-bit or 16-bit")
        return image, encoding
    encoding = msg.encoding
    if encoding not in RAW_LAYOUT:
        raise DatasetError(f"{where}: image encoding {encoding!r}; expected one of {', '.join(RAW_LAYOUT)}")
    dtype, channels = RAW_LAYOUT[encoding]
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if height == 0 or width == 0 or step < row_bytes or data.size < step * height:
        raise DatasetError(f"{where}: image data of {data.size} bytes does not hold {width}x{height} {encoding} "
                           f"with step {step}; the message is truncated or malformed")
    rows = data[: step * height].reshape(height, step)[:, :row_bytes]
    image = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels).astype(dtype.newbyteorder("="))
    image = image[:, :, 0] if channels == 1 else cv2.cvtColor(image, COLOUR_CODES[encoding])
    return image, encoding


@dataclass
class _Topic:
    """One image topic's index: log times (ns) of its messages, the position of each among
    messages sharing its log time, and header stamps (ns)."""

    connection: object
    log_ns: np.ndarray
    occurrence: np.ndarray
    stamp_ns: np.ndarray
    _stream: object = field(default=None, repr=False)
    _next: int = -1


class RosbagSequence(Sequence):
    format_name = "rosbag"

    def __init__(self, path: Path, left_topic: str | None = None, right_topic: str | None = None,
                 depth_topic: str | None = None, calibration: str | Path | None = None,
                 stereo_tolerance: float = 0.001, depth_tolerance: float = 0.02, undistort: bool = True):
        from rosbags.highlevel import AnyReader

        path = Path(path)
        bag = _bag_path(path)
        self.source = str(bag)
        self.name = f"rosbag-{bag.stem}"
        try:
            self._reader = AnyReader([bag])
            self._reader.open()
        except Exception as exc:  # rosbags raises several unrelated error types for foreign or damaged files
            raise DatasetError(f"{bag}: cannot open as a ROS 1 or ROS 2 bag ({exc})") from None
        image_topics = sorted({c.topic for c in self._reader.connections if c.msgtype in IMAGE_TYPES})
        if left_topic is None:
            if right_topic or depth_topic or len(image_topics) != 1:
                raise DatasetError(
                    f"{bag}: {len(image_topics)} image topics ({', '.join(image_topics) or 'none'}); "
                    "choose the camera with the left_topic option (and right_topic / depth_topic)")
            left_topic = image_topics[0]
        for topic in (left_topic, right_topic, depth_topic):
            if topic is not None and topic not in image_topics:
                raise DatasetError(f"{bag}: no image topic {topic!r}; image topics are {', '.join(image_topics)}")
        self.topics = {"left": self._index(left_topic)}
        if right_topic:
            self.topics["right"] = self._index(right_topic)
        if depth_topic:
            self.topics["depth"] = self._index(depth_topic)
        self.frame_rows = self._pair(stereo_tolerance, depth_tolerance)
        left_stamps = self.topics["left"].stamp_ns[self.frame_rows["left"]]
        self.timestamps = check_timestamps(left_stamps * 1e-9, f"{bag} topic {left_topic} header stamps")
        self._setup_calibration(bag, left_topic, right_topic, depth_topic, calibration, undistort)

    def _index(self, topic: str) -> _Topic:
        connections = [c for c in self._reader.connections if c.topic == topic]
        log_ns, stamps = [], []
        for connection, timestamp, raw in self._reader.messages(connections=connections):
            log_ns.append(timestamp)
            stamps.append(_stamp_ns(self._reader.deserialize(raw, connection.msgtype)))
        if not log_ns:
            raise DatasetError(f"{self.source}: topic {topic} has no messages; the sequence has no frames")
        log_ns = np.array(log_ns, dtype=np.int64)
        occurrence = np.zeros(len(log_ns), dtype=np.int64)
        for k in range(1, len(log_ns)):
            occurrence[k] = occurrence[k - 1] + 1 if log_ns[k] == log_ns[k - 1] else 0
        return _Topic(connections, log_ns, occurrence, np.array(stamps, dtype=np.int64))

    def _pair(self, stereo_tolerance: float, depth_tolerance: float) -> dict[str, np.ndarray]:
        left = self.topics["left"]
        rows = {"left": np.arange(len(left.stamp_ns))}
        for name, tolerance in (("right", stereo_tolerance), ("depth", depth_tolerance)):
            if name not in self.topics:
                continue
            other = self.topics[name]
            order_l, order_o = np.argsort(left.stamp_ns, kind="stable"), np.argsort(other.stamp_ns, kind="stable")
            il, io = associate_nearest(left.stamp_ns[order_l] * 1e-9, other.stamp_ns[order_o] * 1e-9, tolerance)
            pairs = dict(zip(order_l[il].tolist(), order_o[io].tolist()))
            keep = np.array([r for r in rows["left"] if r in pairs], dtype=np.int64)
            if keep.size == 0:
                raise DatasetError(f"{self.source}: no {name} image within {tolerance} s of any left image; "
                                   f"expected matching header stamps or a larger {name}_tolerance")
            if keep.size < rows["left"].size:
                log.warning("%s: %d left images have no %s partner and are skipped", self.source,
                            rows["left"].size - keep.size, name)
            rows = {k: v[np.isin(rows["left"], keep)] for k, v in rows.items()}
            rows[name] = np.array([pairs[r] for r in rows["left"]], dtype=np.int64)
        return rows

    def _camera_info(self, image_topic: str):
        namespace = image_topic.rsplit("/", 1)[0]
        connections = [c for c in self._reader.connections
                       if c.msgtype == CAMERA_INFO_TYPE and c.topic == f"{namespace}/camera_info"]
        if not connections:  # messages() with no connections would read every topic
            return None, None
        for connection, _, raw in self._reader.messages(connections=connections):
            return self._reader.deserialize(raw, connection.msgtype), connection.topic
        return None, None

    def _setup_calibration(self, bag: Path, left_topic, right_topic, depth_topic, calibration, undistort) -> None:
        first, encoding = self._message("left", 0)
        height, width = first.shape[:2]
        if encoding in DEPTH_SCALES:
            raise DatasetError(f"{bag}: topic {left_topic} holds {encoding} images; expected an intensity camera "
                               "(give depth topics as depth_topic)")
        depth_scale = None
        if depth_topic:
            _, depth_encoding = self._message("depth", 0)
            if depth_encoding not in DEPTH_SCALES:
                raise DatasetError(f"{bag}: depth_topic {depth_topic} holds {depth_encoding} images; "
                                   f"expected one of {', '.join(DEPTH_SCALES)}")
            depth_scale = DEPTH_SCALES[depth_encoding]
        self.rectifiers: dict[str, Rectifier | None] = {"left": None, "right": None}
        info, info_topic = (None, None) if calibration is not None else self._camera_info(left_topic)
        if info is None:
            if right_topic:
                raise CalibrationError(f"{bag}: stereo needs sensor_msgs/CameraInfo for {left_topic} and "
                                       f"{right_topic} (a calibration YAML describes one camera)")
            calib_path = find_calibration(bag, calibration, [bag.with_suffix(".yaml"), bag.parent / "calibration.yaml"])
            calib_file = read_calibration_yaml(calib_path)
            cal, self.rectifiers["left"] = mono_calibration(calib_file, width, height, calib_path,
                                                            f"{left_topic} frame 0", undistort)
            self.calibration_source = str(calib_path)
            self.recorded_cameras = recorded_camera(calib_file, calib_path)
            self.calibration = Calibration(fx=cal.fx, fy=cal.fy, cx=cal.cx, cy=cal.cy, width=width, height=height,
                                           distortion=cal.distortion, depth_scale=depth_scale)
            return
        P_left, self.rectifiers["left"], distortion = self._camera_from_info(info, info_topic, left_topic, width,
                                                                            height, undistort)
        self.calibration_source = f"{bag} {info_topic}"
        left_rectifier = self.rectifiers["left"]
        if left_rectifier is not None:
            self.recorded_cameras = ((f"{bag} {info_topic}", left_rectifier.K_in, left_rectifier.D_in),)
        baseline = None
        if right_topic:
            right_info, right_info_topic = self._camera_info(right_topic)
            if right_info is None:
                raise CalibrationError(f"{bag}: no sensor_msgs/CameraInfo for the right camera {right_topic}")
            right_image, _ = self._message("right", 0)
            if right_image.shape[:2] != (height, width):
                raise DatasetError(f"{bag}: topic {right_topic} images are {right_image.shape[1]}x"
                                   f"{right_image.shape[0]} but {left_topic} images are {width}x{height}; "
                                   "expected a stereo pair of one size")
            P_right, self.rectifiers["right"], _ = self._camera_from_info(right_info, right_info_topic, right_topic,
                                                                         width, height, undistort)
            right_rectifier = self.rectifiers["right"]
            if right_rectifier is not None:
                self.recorded_cameras += ((f"{bag} {right_info_topic}", right_rectifier.K_in, right_rectifier.D_in),)
            if not P_right[0, 0] > 0:
                raise CalibrationError(f"{bag}: {right_info_topic} P has focal length {P_right[0, 0]}; expected > 0")
            baseline = float((P_left[0, 3] - P_right[0, 3]) / P_right[0, 0])
            if not baseline > 0:
                raise CalibrationError(f"{bag}: {right_info_topic}: baseline from P is {baseline:.4f} m; expected > 0 "
                                       "(the right camera's P[0,3] = -fx * baseline)")
        try:
            self.calibration = Calibration(fx=P_left[0, 0], fy=P_left[1, 1], cx=P_left[0, 2], cy=P_left[1, 2],
                                           width=width, height=height, distortion=distortion, baseline_m=baseline,
                                           depth_scale=depth_scale)
        except CalibrationError as exc:
            raise CalibrationError(f"{bag}: {info_topic}: {exc}") from None

    @staticmethod
    def _camera_from_info(info, info_topic: str, image_topic: str, width: int, height: int, undistort: bool):
        """-> (P (3, 4) of the delivered images, Rectifier or None, distortion left in the images)."""
        K = np.asarray(_field(info, "k", "K"), dtype=np.float64).reshape(3, 3)
        D = np.asarray(_field(info, "d", "D"), dtype=np.float64).reshape(-1)
        R = np.asarray(_field(info, "r", "R"), dtype=np.float64).reshape(3, 3)
        P = np.asarray(_field(info, "p", "P"), dtype=np.float64).reshape(3, 4)
        if (int(info.width), int(info.height)) not in ((width, height), (0, 0)):
            raise CalibrationError(f"{info_topic}: CameraInfo is for {info.width}x{info.height} images but "
                                   f"{image_topic} images are {width}x{height}")
        if not P[0, 0] > 0:  # no rectified projection: the camera itself
            P = np.hstack([K, np.zeros((3, 1))])
        distorted = D.size > 0 and np.any(D != 0)
        if "rect" in image_topic.rsplit("/", 1)[-1] or not distorted:
            return P, None, ()
        if not undistort:
            return np.hstack([K, np.zeros((3, 1))]), None, tuple(D.tolist())
        if D.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{info_topic}: D has {D.size} coefficients; expected an OpenCV model (5 or 8)")
        return P, Rectifier(K, D, R, P[:, :3], (width, height)), ()

    def _message(self, name: str, row: int) -> tuple[np.ndarray, str]:
        """Decode message `row` of topic `name`, continuing the open stream when reading in order."""
        topic = self.topics[name]
        if topic._next != row or topic._stream is None:
            topic._stream = self._reader.messages(connections=topic.connection, start=int(topic.log_ns[row]))
            for _ in range(topic.occurrence[row]):
                next(topic._stream)
        where = f"{self.source} topic {topic.connection[0].topic} message {row}"
        try:
            connection, _, raw = next(topic._stream)
        except StopIteration:
            raise DatasetError(f"{where}: missing from the bag (truncated?)") from None
        topic._next = row + 1
        try:
            msg = self._reader.deserialize(raw, connection.msgtype)
        except Exception as exc:  # rosbags' deserialisers raise plain errors on bad bytes
            raise DatasetError(f"{where}: cannot deserialise {connection.msgtype} ({exc})") from None
        return decode_image(msg, connection.msgtype, where)

    def _load(self, i: int) -> Frame:
        left, _ = self._message("left", int(self.frame_rows["left"][i]))
        cal = self.calibration
        if left.shape != (cal.height, cal.width):
            raise DatasetError(f"{self.source}: left image of frame {i} is {left.shape[1]}x{left.shape[0]}, "
                               f"expected {cal.width}x{cal.height} like frame 0")
        right = depth_m = None
        if "right" in self.topics:
            right, _ = self._message("right", int(self.frame_rows["right"][i]))
            if right.shape != left.shape:
                raise DatasetError(f"{self.source}: right image of frame {i} is {right.shape[1]}x{right.shape[0]} "
                                   f"but the left is {left.shape[1]}x{left.shape[0]}; expected the same size")
            if self.rectifiers["right"] is not None:
                right = self.rectifiers["right"].apply(right)
        if "depth" in self.topics:
            raw, _ = self._message("depth", int(self.frame_rows["depth"][i]))
            if raw.shape != left.shape:
                raise DatasetError(f"{self.source}: depth image of frame {i} is {raw.shape[1]}x{raw.shape[0]} "
                                   f"but the left is {left.shape[1]}x{left.shape[0]}; expected registered images")
            if self.rectifiers["left"] is not None:
                raw = self.rectifiers["left"].apply(raw, nearest=True)
            depth_m = raw.astype(np.float32) / np.float32(cal.depth_scale)
        if self.rectifiers["left"] is not None:
            left = self.rectifiers["left"].apply(left)
        return Frame(index=i, timestamp=float(self.timestamps[i]), left=left, right=right, depth_m=depth_m)

    def close(self) -> None:
        self._reader.close()


@register("rosbag", "ROS 1 .bag file or ROS 2 bag folder (sensor_msgs/Image, CompressedImage)", detect)
def open_rosbag(path: Path, left_topic: str | None = None, right_topic: str | None = None,
                depth_topic: str | None = None, calibration: str | Path | None = None, stereo_tolerance: float = 0.001,
                depth_tolerance: float = 0.02, undistort: bool = True) -> Sequence:
    """left_topic/right_topic/depth_topic: image topics (auto when the bag has one); calibration: YAML
    when there is no CameraInfo; *_tolerance: pairing by header stamp, s; undistort: rectify raw images."""
    return RosbagSequence(path, left_topic, right_topic, depth_topic, calibration, stereo_tolerance,
                          depth_tolerance, undistort)
