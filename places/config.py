"""Configuration of place discovery (density clustering over p(z|d), key-place selection; section III-C)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from keyplaces.core.config_base import StrictModel


class PlacesConfig(StrictModel):
    """Classes over the window's topic mixtures (HDBSCAN or DBSCAN) and the selection-candidate region."""

    clustering: Literal["hdbscan", "dbscan"] = Field(
        "hdbscan", description="hdbscan: DBSCAN over every Eps, each cluster at its most stable density "
                               "(neighbouring areas no longer chain through the frames between them); "
                               "dbscan: the paper's, one Eps")
    eps: float = Field(0.1, gt=0, description="DBSCAN radius Eps in p(z|d) space (Euclidean); also the radius "
                                              "within which key-places' topic signatures chain into one place group")
    min_pts: int = Field(5, ge=1, description="DBSCAN MinPts, counting the point itself (HDBSCAN's min_samples)")
    min_cluster_size: int = Field(10, ge=2, description="HDBSCAN's smallest cluster, in documents (hdbscan only)")
    selection_offset: int = Field(1, ge=0, description="region start, in documents after the window start")
    region_width: int | None = Field(None, ge=1, description="region width in documents; None = the fold-in")
    max_noise_gap: int = Field(3, ge=0, description="noise runs up to this long inside one cluster join its class")
    min_class_frames: int | None = Field(None, ge=1, description="shorter runs are noise; None = min_pts")
    noise_fill_frames: int = Field(
        10, ge=0, description="a run of at most this many frames left as noise between key-places' frames takes "
                              "their places in frame_places.csv and the segmentation (the earlier half the place "
                              "before, the later half the place after); 0: noise stays noise")
    mode: Literal["spatial", "temporal"] = Field(
        "spatial", description="spatial: key-places along a route; temporal: exemplars of one view over time")
