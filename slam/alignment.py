"""Sub-pixel alignment of tracked keypoints to their previous observation, with the magnification
between the two frames compensated.

Translation-only KLT between a patch and its magnified image is biased: under a zoom about the
tracked point, the window's texture moves outwards and the least-squares translation follows
the texture's centroid, a fraction of a pixel per frame, always the same way for one patch. Frame
to frame, along a track walked towards, that bias adds up linearly (measured on the synthetic
office: ~0.1 px per frame, 2 px after ~20 frames, the main reason tracks left their ground-truth
point). Here each previous patch is first resampled at the magnification the geometry predicts
(landmark depth in the previous frame / in this one) about its point, so the template KLT
aligns already has this frame's scale.

All patches go into one canvas image the size of this frame (cv2.calcOpticalFlowPyrLK needs two
images of the same size), one cell per point, by a single cv2.remap; KLT then runs once from the
cells' centres to the detections.
"""

from __future__ import annotations

import cv2
import numpy as np


def align_magnified(previous: np.ndarray, current: np.ndarray, previous_xy: np.ndarray, detected_xy: np.ndarray,
                    magnification: np.ndarray, window_px: int, iterations: int = 10,
                    epsilon: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """KLT of points from `previous` into `current`, each previous patch magnified first.

    previous, current: (H, W) uint8 images. previous_xy: (M, 2) float32 points in `previous`;
    detected_xy: (M, 2) float32 start positions in `current`; magnification: (M,) float64 scale of
    the current view over the previous one at each point (1: same scale; NaN or <= 0 taken as 1).
    window_px: KLT window side. Returns the aligned positions (M, 2) float32 and (M,) bool, False
    where KLT failed.
    """
    m = len(previous_xy)
    out = detected_xy.astype(np.float32).copy()
    ok = np.zeros(m, dtype=bool)
    if m == 0:
        return out, ok
    h, w = current.shape[:2]
    half = window_px // 2 + 2                    # the window plus a margin for the image derivatives
    cell = 2 * half + 1
    cols, rows = w // cell, h // cell
    per_canvas = cols * rows
    if per_canvas == 0:
        return out, ok
    scale = np.where(np.isfinite(magnification) & (magnification > 0), magnification, 1.0).astype(np.float32)
    offsets = np.arange(-half, half + 1, dtype=np.float32)
    for start in range(0, m, per_canvas):
        idx = np.arange(start, min(start + per_canvas, m))
        n = len(idx)
        n_rows = -(-n // cols)
        # canvas pixel (centre + d) samples previous at (point + d / scale)
        grid_x = np.full((n_rows, cols, cell, cell), -1.0, np.float32)
        grid_y = np.full((n_rows, cols, cell, cell), -1.0, np.float32)
        r, c = np.divmod(np.arange(n), cols)
        inv = (1.0 / scale[idx])[:, None, None]
        grid_x[r, c] = previous_xy[idx, 0][:, None, None] + offsets[None, None, :] * inv
        grid_y[r, c] = previous_xy[idx, 1][:, None, None] + offsets[None, :, None] * inv
        map_x = grid_x.transpose(0, 2, 1, 3).reshape(n_rows * cell, cols * cell)
        map_y = grid_y.transpose(0, 2, 1, 3).reshape(n_rows * cell, cols * cell)
        canvas = np.zeros((h, w), np.uint8)
        canvas[:n_rows * cell, :cols * cell] = cv2.remap(previous, map_x, map_y, cv2.INTER_LINEAR,
                                                         borderMode=cv2.BORDER_REPLICATE)
        centres = np.stack([c * cell + half, r * cell + half], axis=1).astype(np.float32).reshape(-1, 1, 2)
        moved, status, _ = cv2.calcOpticalFlowPyrLK(
            canvas, current, centres, out[idx].reshape(-1, 1, 2).copy(), winSize=(window_px, window_px), maxLevel=0,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, epsilon),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        out[idx] = moved.reshape(-1, 2)
        ok[idx] = status.ravel() == 1
    return out, ok
