"""Layout detection picks the right loader where layouts nest inside each other."""

import numpy as np
import pytest

from keyplaces.core.errors import DatasetError
from keyplaces.datasets import detect_format
from test_euroc import make_euroc
from test_folder_video import make_folder, make_video
from test_kitti import make_kitti
from test_rosbag import STAMPS, BagWriter
from test_tum import make_tum


def test_nested_layouts_detect_as_the_outer_format(tmp_path):
    kitti = make_kitti(tmp_path / "kitti" / "sequences" / "00")
    assert detect_format(kitti) == "kitti"
    assert detect_format(tmp_path / "kitti") == "kitti"
    assert detect_format(kitti / "image_0") == "images"  # a folder of images on its own
    euroc = make_euroc(tmp_path / "euroc")
    assert detect_format(euroc) == detect_format(euroc / "mav0") == "euroc"
    assert detect_format(euroc / "mav0" / "cam0" / "data") == "images"
    tum = make_tum(tmp_path / "rgbd_dataset_freiburg1_x", n=2, gt=False)
    assert detect_format(tum) == "tum" and detect_format(tum / "rgb") == "images"
    assert detect_format(make_video(tmp_path / "v.mp4", n=2)) == "video"
    bag = BagWriter(tmp_path / "ros2", ros1=False)
    bag.image("/cam/image", STAMPS[0], np.zeros((4, 4), np.uint8), "mono8")
    bag.close()
    assert detect_format(tmp_path / "ros2") == "rosbag"
    assert detect_format(next((tmp_path / "ros2").glob("*.db3"))) == "rosbag"


def test_folder_without_images_is_unknown(tmp_path):
    make_folder(tmp_path / "x" / "inner", n=1)
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        detect_format(tmp_path / "x")
