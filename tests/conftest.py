from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path inside ../shared/data, skipping the test with the reason when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not present: {path} (see ../shared/data/README.md)")
    return path


def sampson_errors(pa, pb, T_b_a, K):
    """(N,) Sampson distances in pixels of matches pa -> pb (N, 2) under the relative pose T_b_a (4, 4)."""
    import numpy as np

    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    K_inv = np.linalg.inv(K)
    F = K_inv.T @ tx @ R @ K_inv
    xa = np.column_stack([pa, np.ones(len(pa))])
    xb = np.column_stack([pb, np.ones(len(pb))])
    Fxa, Ftxb = xa @ F.T, xb @ F
    return np.abs(np.einsum("ij,ij->i", xb, Fxa)) / np.sqrt(
        Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2)


def revisit_linking(place_groups, areas, first_lap_end: int) -> dict:
    """How well later laps are linked to the first: the revisiting frames (after first_lap_end, in an
    area the first lap visited) whose place group (-1: none) is one that some first-lap frame of
    the same area has. place_groups, areas: (N,) int per frame."""
    import numpy as np

    place_groups, areas = np.asarray(place_groups), np.asarray(areas)
    first = np.arange(len(areas)) < first_lap_end
    groups_of_area = {a: set(place_groups[first & (areas == a)].tolist()) - {-1} for a in np.unique(areas[first])}
    revisiting = [f for f in range(first_lap_end, len(areas)) if areas[f] in groups_of_area]
    linked = [f for f in revisiting if place_groups[f] in groups_of_area[areas[f]]]
    return {"revisiting": len(revisiting), "linked": len(linked),
            "share": len(linked) / len(revisiting) if revisiting else None}


def link_distances_m(loops: list[dict], gt_poses) -> list[float]:
    """Ground-truth distance (metres) between the two frames of every accepted loop or same-place
    link of a loops.json candidate list."""
    import numpy as np

    return [float(np.linalg.norm(gt_poses[c["query_frame"]][:3, 3] - gt_poses[c["candidate_frame"]][:3, 3]))
            for c in loops if c["accepted"] or c["same_place"]]
