"""The monocular start: a reference frame whose keypoints are followed frame to frame by KLT until
their parallax allows a two-view start (essential matrix, then triangulation). `FrontEnd` makes the
first two keyframes and landmarks from what `two_view_start` returns."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from keyplaces.core.types import Frame
from keyplaces.slam.features import Features
from keyplaces.slam.geometry import triangulate

_KLT = {"winSize": (21, 21), "maxLevel": 3, "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}


@dataclass
class MonoReference:
    """The first frame of a pending start. rows (M,) int64: the keypoints of `features` still
    followed; positions (M, 2) float32: where they are in the last frame followed, whose left
    image is `image`."""

    frame: Frame
    features: Features
    T_w_c: np.ndarray
    rows: np.ndarray
    positions: np.ndarray
    image: np.ndarray

    @classmethod
    def start(cls, frame: Frame, features: Features, T_w_c: np.ndarray) -> MonoReference:
        return cls(frame, features, T_w_c, np.arange(len(features)), features.keypoints.copy(), frame.left)

    def follow(self, image: np.ndarray, min_points: int) -> bool:
        """Move the surviving keypoints into `image` by pyramidal KLT with a forward-backward check;
        False (and the reference unchanged) when fewer than min_points survive: it must restart."""
        prev = self.positions.reshape(-1, 1, 2).astype(np.float32)
        if len(prev) == 0:
            return False
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(self.image, image, prev, None, **_KLT)
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(image, self.image, nxt, None, **_KLT)
        fb = np.linalg.norm((back - prev).reshape(-1, 2), axis=1)
        xy = nxt.reshape(-1, 2)
        h, w = image.shape[:2]
        ok = (status.ravel() == 1) & (status_back.ravel() == 1) & (fb < 1.0)
        ok &= (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
        if ok.sum() < min_points:
            return False
        self.rows, self.positions, self.image = self.rows[ok], xy[ok], image
        return True

    def parallax_px(self) -> float:
        """Median distance the followed keypoints moved since the reference frame."""
        start = self.features.keypoints[self.rows].astype(np.float64)
        return float(np.median(np.linalg.norm(start - self.positions.astype(np.float64), axis=1)))

    def associate(self, features: Features, radius_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Reference keypoint rows and the keypoints of `features` paired where a followed point lands
        within radius_px of one, one to one: two (M,) int64 arrays. No descriptor check: after many
        frames of forward motion a corner's ORB descriptor has changed, its KLT track has not."""
        if len(features) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        dist, nearest = cKDTree(features.keypoints).query(self.positions, distance_upper_bound=radius_px)
        close = np.isfinite(dist)
        ia, ib = self.rows[close], nearest[close].astype(np.int64)
        unique_b, counts = np.unique(ib, return_counts=True)
        single = np.isin(ib, unique_b[counts == 1])
        return ia[single], ib[single]


def two_view_start(pa: np.ndarray, pb: np.ndarray, K: np.ndarray, scale: float, min_inliers: int):
    """T_cur_ref (4, 4) from an essential matrix between pixels pa (reference) and pb (current),
    its translation `scale` long, with the (M,) bool mask of the pairs triangulated well and their
    points (float32, reference frame); None if too weak."""
    E, mask = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, mask = cv2.recoverPose(E, pa, pb, K, mask=mask)
    if n < min_inliers:
        return None
    T_cur_ref = np.eye(4)
    T_cur_ref[:3, :3], T_cur_ref[:3, 3] = R, t.ravel() * scale
    X, ok = triangulate(pa, pb, np.eye(4), T_cur_ref, K)
    good = ok & (mask.ravel() > 0)
    if good.sum() < min_inliers:
        return None
    return T_cur_ref, good, X[good].astype(np.float32)
