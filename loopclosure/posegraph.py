"""A GTSAM pose graph of keyframes: odometry, a prior, robust loop closures, iSAM2 and batch LM.

Nodes are keyframes with non-negative int ids, used directly as GTSAM keys. Every covariance is
(6, 6) float64 in GTSAM's Pose3 tangent order, **rotation first (rad), then translation (m)**, for
a right perturbation: the true T_a_b is `T_a_b @ Exp(xi)` with `xi ~ N(0, covariance)`, xi
expressed in frame b. A front end reporting translation-first covariances converts with
`covariance_translation_first_to_gtsam`.

The iSAM2 loop follows GTSAM's Pose3ISAM2Example: `add_*` calls buffer new factors and values,
`update()` hands the buffers to iSAM2 and clears them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from keyplaces.core.atomic_io import atomic_write_text

logger = logging.getLogger(__name__)

ROBUST_KERNELS = ("huber", "cauchy")
CHI2_6DOF_99 = 16.812  # chi-square quantile, 6 degrees of freedom, 0.99


def covariance_translation_first_to_gtsam(covariance: np.ndarray) -> np.ndarray:
    """(6, 6) covariance ordered [translation, rotation] -> GTSAM's [rotation, translation].

    The same permutation converts back (it is its own inverse).
    """
    order = [3, 4, 5, 0, 1, 2]
    covariance = np.asarray(covariance, dtype=np.float64)
    return covariance[np.ix_(order, order)]


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: expected a finite (4, 4) pose, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) <= 0:
        raise ValueError(f"{what}: the rotation block is not a rotation matrix")
    return T


def _check_covariance(covariance: np.ndarray, what: str) -> np.ndarray:
    covariance = np.asarray(covariance, dtype=np.float64)
    if covariance.shape != (6, 6) or not np.all(np.isfinite(covariance)):
        raise ValueError(f"{what}: expected a finite (6, 6) covariance, got shape {covariance.shape}")
    if not np.allclose(covariance, covariance.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{what}: covariance is not symmetric")
    if np.linalg.eigvalsh(covariance).min() <= 0:
        raise ValueError(f"{what}: covariance is not positive definite")
    return 0.5 * (covariance + covariance.T)


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def _robust_estimator(robust: str, k: float):
    if k <= 0 or not np.isfinite(k):
        raise ValueError(f"robust kernel parameter k={k!r}: expected a positive number")
    if robust == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(k)
    if robust == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    raise ValueError(f"robust kernel {robust!r}: expected one of {ROBUST_KERNELS}")


@dataclass
class _FactorRecord:
    """One factor as the caller added it; `isam_index` is None while it waits in the buffer."""

    kind: str  # "odometry" | "loop"
    a: int
    b: int
    T_a_b: np.ndarray
    covariance: np.ndarray
    factor: gtsam.BetweenFactorPose3
    gaussian_factor: gtsam.BetweenFactorPose3
    estimator: object = None
    robust: str | None = None
    k: float | None = None
    isam_index: int | None = None


@dataclass(frozen=True)
class LoopResidual:
    """The consistency of one loop factor with the current estimate.

    chi2: squared Mahalanobis norm of the factor's error under its Gaussian covariance (the
    whitened error's squared norm, before the robust kernel). weight: the robust kernel's weight
    at that error (1 = fully trusted, near 0 = effectively ignored).
    """

    factor_id: int
    a: int
    b: int
    chi2: float
    weight: float


class PoseGraph:
    """Keyframe pose graph with iSAM2 incremental optimisation.

    prior_sigmas: (6,) rotation (rad) then translation (m) standard deviations of the prior that
    anchors the first node. relinearize_threshold, relinearize_skip: iSAM2 parameters.
    lm_max_iterations: for `optimize_batch`.

    Factor ids returned by `add_odometry` / `add_loop` are stable handles (they survive removals).
    """

    def __init__(self, prior_sigmas=(1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6),
                 relinearize_threshold: float = 1e-3, relinearize_skip: int = 1,
                 lm_max_iterations: int = 100):
        self.prior_sigmas = np.asarray(prior_sigmas, dtype=np.float64)
        if self.prior_sigmas.shape != (6,) or np.any(self.prior_sigmas <= 0):
            raise ValueError(f"prior_sigmas {prior_sigmas!r}: expected 6 positive numbers")
        self.relinearize_threshold = relinearize_threshold
        self.relinearize_skip = relinearize_skip
        self.lm_max_iterations = lm_max_iterations

        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        # QR, not the default Cholesky: bundle-adjustment covariances with condition numbers near 1e6
        # made Cholesky report an indeterminate system (the KITTI-00 town, 870 nodes) that QR solves.
        params.setFactorization("QR")
        self.isam_ = gtsam.ISAM2(params)
        self.initial_: dict[int, np.ndarray] = {}
        self.factors_: dict[int, _FactorRecord] = {}
        self.first_node_: int | None = None
        self.prior_factor_: gtsam.PriorFactorPose3 | None = None
        self._next_factor_id = 0
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_factor_ids: list[int | None] = []  # None marks the prior
        self._new_values = gtsam.Values()
        self._pending_removals: list[int] = []
        self._estimate_cache: gtsam.Values | None = gtsam.Values()
        # What each update() gave iSAM2, so that a loaded graph can rebuild the same iSAM2 state
        # (loopclosure/persistence.py): factor ids (None: the prior), node ids, removed iSAM2
        # indices and the number of extra iterations run; removed_factors_ keeps the loops that
        # left iSAM2 after they had entered it.
        self.history_: list[dict] = []
        self.removed_factors_: dict[int, _FactorRecord] = {}

    # ---- building -------------------------------------------------------------------------

    def __contains__(self, kf_id: int) -> bool:
        return int(kf_id) in self.initial_

    @property
    def n_nodes(self) -> int:
        return len(self.initial_)

    def add_node(self, kf_id: int, T_w_c_initial: np.ndarray) -> PoseGraph:
        """Add keyframe `kf_id` with initial pose T_w_c (4, 4) float64. The first node gets the prior."""
        kf_id = self._check_id(kf_id)
        if kf_id in self.initial_:
            raise ValueError(f"node {kf_id} is already in the pose graph")
        T = _check_pose(T_w_c_initial, f"initial pose of node {kf_id}")
        self.initial_[kf_id] = T.copy()
        self._new_values.insert(kf_id, _pose3(T))
        if self.first_node_ is None:
            self.first_node_ = kf_id
            noise = gtsam.noiseModel.Diagonal.Sigmas(self.prior_sigmas)
            self.prior_factor_ = gtsam.PriorFactorPose3(kf_id, _pose3(T), noise)
            self._new_factors.add(self.prior_factor_)
            self._new_factor_ids.append(None)
        return self

    def add_odometry(self, a: int, b: int, T_a_b: np.ndarray, covariance: np.ndarray) -> int:
        """A BetweenFactorPose3 from node a to node b. covariance: (6, 6), rotation first. -> factor id."""
        return self._add_between("odometry", a, b, T_a_b, covariance, None, None)

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray, covariance: np.ndarray,
                 robust: str | None = "cauchy", k: float = 1.0) -> int:
        """A loop-closure BetweenFactorPose3 with a robust noise model. -> factor id.

        robust: "huber" or "cauchy" (None: plain Gaussian, for comparison); k: the kernel's
        parameter on the whitened error norm.
        """
        return self._add_between("loop", a, b, T_a_b, covariance, robust, None if robust is None else float(k))

    def remove_loop(self, factor_id: int) -> PoseGraph:
        """Drop a loop factor; it leaves iSAM2 at the next `update()`."""
        record = self.factors_.get(factor_id)
        if record is None or record.kind != "loop":
            raise KeyError(f"factor {factor_id} is not a loop factor of this pose graph")
        del self.factors_[factor_id]
        if record.isam_index is None:
            position = self._new_factor_ids.index(factor_id)
            kept = gtsam.NonlinearFactorGraph()
            for i in range(self._new_factors.size()):
                if i != position:
                    kept.add(self._new_factors.at(i))
            self._new_factors = kept
            del self._new_factor_ids[position]
        else:
            self._pending_removals.append(record.isam_index)
            self.removed_factors_[factor_id] = record
        logger.debug("loop factor %d (%d-%d) removed", factor_id, record.a, record.b)
        return self

    def _check_id(self, kf_id) -> int:
        if isinstance(kf_id, bool) or not isinstance(kf_id, (int, np.integer)) or kf_id < 0:
            raise ValueError(f"node id {kf_id!r}: expected a non-negative int")
        return int(kf_id)

    def _add_between(self, kind, a, b, T_a_b, covariance, robust, k) -> int:
        a, b = self._check_id(a), self._check_id(b)
        for node in (a, b):
            if node not in self.initial_:
                raise KeyError(f"{kind} factor {a}-{b}: node {node} was not added (add_node first)")
        if a == b:
            raise ValueError(f"{kind} factor {a}-{b}: a factor needs two different nodes")
        T_a_b = _check_pose(T_a_b, f"{kind} factor {a}-{b}")
        covariance = _check_covariance(covariance, f"{kind} factor {a}-{b}")
        gaussian = gtsam.noiseModel.Gaussian.Covariance(covariance)
        gaussian_factor = gtsam.BetweenFactorPose3(a, b, _pose3(T_a_b), gaussian)
        estimator = None
        factor = gaussian_factor
        if robust is not None:
            estimator = _robust_estimator(robust, k)
            factor = gtsam.BetweenFactorPose3(a, b, _pose3(T_a_b), gtsam.noiseModel.Robust.Create(estimator, gaussian))
        factor_id = self._next_factor_id
        self._next_factor_id += 1
        self.factors_[factor_id] = _FactorRecord(kind, a, b, T_a_b.copy(), covariance, factor, gaussian_factor,
                                                 estimator, robust, k)
        self._new_factors.add(factor)
        self._new_factor_ids.append(factor_id)
        return factor_id

    # ---- optimisation ---------------------------------------------------------------------

    def update(self, max_extra_iterations: int = 0) -> PoseGraph:
        """Hand the buffered factors, values and removals to iSAM2, then clear the buffers.

        max_extra_iterations: further iSAM2 updates without new factors, each relinearising and
        re-solving once more, until no variable needs relinearising (every delta below
        `relinearize_threshold`: the estimate has stopped moving). A
        loop closure after long drift needs them: a robust kernel starts far from its solution,
        down-weights the loop, and reaches the solution only over several re-linearisations.
        """
        batch = {"factors": list(self._new_factor_ids), "values": [int(k) for k in self._new_values.keys()],
                 "removals": list(self._pending_removals), "extra_iterations": 0}
        self.history_.append(batch)
        result = self.isam_.update(self._new_factors, self._new_values, self._pending_removals)
        indices = list(result.getNewFactorsIndices())
        for factor_id, index in zip(self._new_factor_ids, indices, strict=True):
            if factor_id is not None:
                self.factors_[factor_id].isam_index = int(index)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_factor_ids = []
        self._new_values = gtsam.Values()
        self._pending_removals = []
        self._estimate_cache = None  # computed when asked for: calculateEstimate is O(n)
        for _ in range(max_extra_iterations):
            batch["extra_iterations"] += 1
            # Converged once no variable's delta exceeds the relinearisation threshold.
            if self.isam_.update().getVariablesRelinearized() == 0:
                break
        return self

    @property
    def _estimate(self) -> gtsam.Values:
        if self._estimate_cache is None:
            self._estimate_cache = self.isam_.calculateEstimate()
        return self._estimate_cache

    def full_graph(self) -> gtsam.NonlinearFactorGraph:
        """Every live factor (prior, odometry, loops, buffered or not) as one factor graph."""
        graph = gtsam.NonlinearFactorGraph()
        if self.prior_factor_ is not None:
            graph.add(self.prior_factor_)
        for record in self.factors_.values():
            graph.add(record.factor)
        return graph

    def _initial_values(self) -> gtsam.Values:
        values = gtsam.Values()
        for kf_id, T in self.initial_.items():
            values.insert(kf_id, _pose3(T))
        return values

    def optimize_batch(self, from_initial: bool = True) -> dict[int, np.ndarray]:
        """Levenberg-Marquardt on the whole graph; returns {id: (4, 4) T_w_c} without touching iSAM2.

        from_initial: start from the initial poses (True) or from the current iSAM2 estimate.
        """
        start = self._initial_values() if from_initial or self._estimate.size() != len(self.initial_) \
            else self._estimate
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.lm_max_iterations)
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        result = gtsam.LevenbergMarquardtOptimizer(self.full_graph(), start, params).optimize()
        return {kf_id: result.atPose3(kf_id).matrix() for kf_id in self.initial_}

    # ---- results --------------------------------------------------------------------------

    def _current_values(self) -> gtsam.Values:
        """The iSAM2 estimate, with initial poses for nodes still waiting in the buffer."""
        values = gtsam.Values(self._estimate)
        for kf_id, T in self.initial_.items():
            if not values.exists(kf_id):
                values.insert(kf_id, _pose3(T))
        return values

    def poses(self) -> dict[int, np.ndarray]:
        """{node id: (4, 4) float64 T_w_c}: the iSAM2 estimate (initial poses before the first update)."""
        values = self._current_values()
        return {kf_id: values.atPose3(kf_id).matrix() for kf_id in self.initial_}

    def pose(self, kf_id: int) -> np.ndarray:
        """(4, 4) float64 T_w_c of one node: its estimate, or its initial pose before it was optimised."""
        if kf_id not in self.initial_:
            raise KeyError(f"node {kf_id} is not in the pose graph")
        if self._estimate_cache is None and self.isam_.valueExists(kf_id):
            return self.isam_.calculateEstimatePose3(kf_id).matrix()
        if self._estimate.exists(kf_id):
            return self._estimate.atPose3(kf_id).matrix()
        return self.initial_[kf_id].copy()

    def marginal_covariance(self, kf_id: int) -> np.ndarray:
        """(6, 6) marginal covariance of node `kf_id` (rotation first), from iSAM2 after `update()`."""
        if not self._estimate.exists(kf_id):
            raise KeyError(f"node {kf_id} has not been optimised yet (call update())")
        return np.asarray(self.isam_.marginalCovariance(kf_id))

    def loop_innovation_chi2(self, a: int, b: int, T_a_b: np.ndarray, covariance: np.ndarray) -> float:
        """Chi-square of a candidate loop against the current estimate, before adding it.

        The innovation e = Log(T_a_b_measured^-1 T_a_b_estimated) is weighed by the measurement's
        covariance plus the estimate's: with right perturbations of the nodes,
        T_a_b_est -> T_a_b_est Exp(x_b - Ad_{T_a_b^-1} x_a), so that part is J C_ab J^T with
        J = [-Ad_{T_a_b^-1}, I] and C_ab the iSAM2 joint marginal of (a, b). A loop far outside
        the drift the graph admits (chi2 >> CHI2_6DOF_99) is a false loop and should not be added.
        Both nodes must have been optimised (`update()`).
        """
        for node in (a, b):
            if not self._estimate.exists(node):
                raise KeyError(f"loop {a}-{b}: node {node} has not been optimised yet (call update())")
        T_a_b = _check_pose(T_a_b, f"loop {a}-{b}")
        covariance = _check_covariance(covariance, f"loop {a}-{b}")
        estimated = self._estimate.atPose3(a).between(self._estimate.atPose3(b))
        error = _pose3(T_a_b).localCoordinates(estimated)
        joint = self.isam_.jointMarginalCovariance([a, b]).fullMatrix()
        jacobian = np.hstack([-estimated.inverse().AdjointMap(), np.eye(6)])
        innovation_cov = jacobian @ joint @ jacobian.T + covariance
        return float(error @ np.linalg.solve(innovation_cov, error))

    def loop_ids(self) -> list[int]:
        return [fid for fid, r in self.factors_.items() if r.kind == "loop"]

    def loop_residuals(self, poses: dict[int, np.ndarray] | None = None) -> list[LoopResidual]:
        """Chi-square of every loop factor at `poses` (default: the current estimate).

        A correct loop has chi2 ~ chi-square(6) (99 % below `CHI2_6DOF_99`); a loop that fights the
        rest of the graph stands out by a far larger value.
        """
        if poses is None:
            values = self._current_values()
        else:
            values = gtsam.Values()
            for kf_id, T in poses.items():
                values.insert(kf_id, _pose3(T))
        out = []
        for factor_id, record in self.factors_.items():
            if record.kind != "loop":
                continue
            chi2 = 2.0 * record.gaussian_factor.error(values)
            weight = float(record.estimator.weight(np.sqrt(chi2))) if record.estimator is not None else 1.0
            out.append(LoopResidual(factor_id, record.a, record.b, float(chi2), weight))
        return out

    def prune_inconsistent_loops(self, chi2_threshold: float = CHI2_6DOF_99, max_extra_iterations: int = 50,
                                 max_removals: int | None = None) -> list[LoopResidual]:
        """Remove the worst loop while its chi2 exceeds the threshold, re-optimising after each.

        One at a time, because a single false loop bends the map and raises the residuals of
        correct loops too. Returns the removed loops' residuals (as measured when removed).
        """
        removed = []
        self.update(max_extra_iterations)
        while max_removals is None or len(removed) < max_removals:
            residuals = self.loop_residuals()
            if not residuals:
                break
            worst = max(residuals, key=lambda r: r.chi2)
            if worst.chi2 <= chi2_threshold:
                break
            logger.info("rejecting loop %d-%d: chi2 %.1f > %.1f", worst.a, worst.b, worst.chi2, chi2_threshold)
            self.remove_loop(worst.factor_id)
            self.update(max_extra_iterations)
            removed.append(worst)
        return removed

    def export_g2o(self, path: str | Path) -> Path:
        """Write the graph to `path` in g2o format (VERTEX_SE3:QUAT / EDGE_SE3:QUAT), atomically.

        Vertices hold the current estimate. Edges hold the Gaussian information matrix (g2o
        orders it translation first; robust kernels have no place in the format and are left
        out, so a loop reads back as a plain Gaussian edge). The prior is not written; g2o
        readers anchor the first vertex themselves.
        """
        return atomic_write_text(path, self.to_g2o())

    def to_g2o(self) -> str:
        values = self._current_values()
        lines = []
        for kf_id in sorted(self.initial_):
            lines.append(f"VERTEX_SE3:QUAT {kf_id} {_g2o_pose(values.atPose3(kf_id))}")
        g2o_order = [3, 4, 5, 0, 1, 2]
        upper = np.triu_indices(6)
        for record in self.factors_.values():
            information = np.linalg.inv(record.covariance)[np.ix_(g2o_order, g2o_order)]
            info_text = " ".join(f"{v:.17g}" for v in information[upper])
            lines.append(f"EDGE_SE3:QUAT {record.a} {record.b} {_g2o_pose(_pose3(record.T_a_b))} {info_text}")
        return "\n".join(lines) + "\n"


def _g2o_pose(pose: gtsam.Pose3) -> str:
    t = pose.translation()
    q = pose.rotation().toQuaternion()
    return " ".join(f"{v:.17g}" for v in (t[0], t[1], t[2], q.x(), q.y(), q.z(), q.w()))


# ---- sparse key-place graph ------------------------------------------------------------------

def compose_with_covariance(T_a_b: np.ndarray, cov_a_b: np.ndarray, T_b_c: np.ndarray,
                            cov_b_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_a_c = T_a_b T_b_c and its (6, 6) covariance, both inputs independent.

    With right perturbations (rotation first), T_a_b Exp(x1) T_b_c Exp(x2)
    = T_a_b T_b_c Exp(Ad_{T_b_c^-1} x1) Exp(x2) ~ T_a_c Exp(Ad_{T_b_c^-1} x1 + x2), so
    cov_a_c = Ad_{T_b_c^-1} cov_a_b Ad_{T_b_c^-1}^T + cov_b_c (first order).
    """
    T_b_c_pose = _pose3(T_b_c)
    adjoint = T_b_c_pose.inverse().AdjointMap()
    cov_a_c = adjoint @ np.asarray(cov_a_b, dtype=np.float64) @ adjoint.T + np.asarray(cov_b_c, dtype=np.float64)
    T_a_c = (_pose3(T_a_b) * T_b_c_pose).matrix()
    return T_a_c, 0.5 * (cov_a_c + cov_a_c.T)


@dataclass(frozen=True)
class FrameReference:
    """A frame tied to a graph node: T_w_frame = T_w_node @ T_node_frame. T_node_frame: (4, 4) float64."""

    node_id: int
    T_node_frame: np.ndarray


def frame_poses_from_nodes(node_poses: dict[int, np.ndarray],
                           references: dict[int, FrameReference]) -> dict[int, np.ndarray]:
    """{frame id: (4, 4) T_w_frame}: each frame's reference node's (optimised) pose composed with the
    frame's fixed relative pose to it. Frames whose node is missing from `node_poses` raise KeyError."""
    out = {}
    for frame_id, ref in references.items():
        if ref.node_id not in node_poses:
            raise KeyError(f"frame {frame_id}: reference node {ref.node_id} has no pose")
        out[frame_id] = node_poses[ref.node_id] @ ref.T_node_frame
    return out


class SparsePoseGraph:
    """A pose graph whose nodes are only the key-places (plus the first frame, the anchor).

    Feed it every frame's odometry in order (`add_odometry(a, b, ...)`, a the latest frame);
    `add_keyplace(frame_id)` turns a frame seen since the last node into a node, joined to the
    previous node by one factor: the odometry in between composed, its covariance propagated
    (`compose_with_covariance`). Key-places may be declared late (places/ picks a cluster's
    midpoint after the fact): the frames after it are re-referenced to it. Every frame keeps a
    `FrameReference` to the node before it, so `frame_poses()` gives the whole trajectory.

    graph: the PoseGraph holding the nodes (a new default one when None).
    """

    def __init__(self, graph: PoseGraph | None = None):
        self.graph = graph if graph is not None else PoseGraph()
        self.references_: dict[int, FrameReference] = {}
        self.keyplaces_: list[int] = []
        self.anchor_: int | None = None
        self.last_node_: int | None = None
        self.last_frame_: int | None = None
        # Odometry steps since the last node: (frame id, T_prev_frame, cov_prev_frame), in order.
        self._steps: list[tuple[int, np.ndarray, np.ndarray]] = []

    def add_anchor(self, frame_id: int, T_w_c: np.ndarray) -> SparsePoseGraph:
        """The first frame: becomes the first node, with the graph's prior."""
        if self.anchor_ is not None:
            raise ValueError(f"the sparse graph already has its anchor (frame {self.anchor_})")
        self.graph.add_node(frame_id, T_w_c)
        self.anchor_ = self.last_node_ = self.last_frame_ = int(frame_id)
        self.references_[int(frame_id)] = FrameReference(int(frame_id), np.eye(4))
        return self

    def add_odometry(self, a: int, b: int, T_a_b: np.ndarray, covariance: np.ndarray) -> SparsePoseGraph:
        """Odometry from the latest frame a to the new frame b; covariance (6, 6), rotation first."""
        if self.anchor_ is None:
            raise ValueError("add_anchor(first frame, pose) must come before odometry")
        if a != self.last_frame_:
            raise ValueError(f"odometry {a}-{b}: expected it to start at the latest frame {self.last_frame_}")
        if b in self.references_:
            raise ValueError(f"odometry {a}-{b}: frame {b} was already added")
        T_a_b = _check_pose(T_a_b, f"odometry {a}-{b}")
        covariance = _check_covariance(covariance, f"odometry {a}-{b}")
        self._steps.append((int(b), T_a_b, covariance))
        previous = self.references_[a]
        self.references_[int(b)] = FrameReference(previous.node_id, previous.T_node_frame @ T_a_b)
        self.last_frame_ = int(b)
        return self

    def add_keyplace(self, frame_id: int) -> int:
        """Make `frame_id` (a frame after the last node) a node. -> the id of the composed odometry factor."""
        position = next((i for i, step in enumerate(self._steps) if step[0] == frame_id), None)
        if position is None:
            raise ValueError(
                f"frame {frame_id} cannot become a key-place: it is not among the frames since the last "
                f"node {self.last_node_} (key-places must be declared in frame order)"
            )
        T_node_f, cov_node_f = self._steps[0][1], self._steps[0][2]
        for _, T_step, cov_step in self._steps[1:position + 1]:
            T_node_f, cov_node_f = compose_with_covariance(T_node_f, cov_node_f, T_step, cov_step)
        T_w_node = self.graph.pose(self.last_node_)
        self.graph.add_node(frame_id, T_w_node @ T_node_f)
        factor_id = self.graph.add_odometry(self.last_node_, frame_id, T_node_f, cov_node_f)
        self.keyplaces_.append(int(frame_id))
        self.last_node_ = int(frame_id)
        self._steps = self._steps[position + 1:]
        self.references_[int(frame_id)] = FrameReference(int(frame_id), np.eye(4))
        T_f_g = np.eye(4)
        for g, T_step, _ in self._steps:
            T_f_g = T_f_g @ T_step
            self.references_[g] = FrameReference(int(frame_id), T_f_g)
        return factor_id

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray, covariance: np.ndarray,
                 robust: str | None = "cauchy", k: float = 1.0) -> int:
        """A loop between two nodes (key-places or the anchor); see PoseGraph.add_loop."""
        return self.graph.add_loop(a, b, T_a_b, covariance, robust, k)

    def update(self, max_extra_iterations: int = 0) -> SparsePoseGraph:
        self.graph.update(max_extra_iterations)
        return self

    def poses(self) -> dict[int, np.ndarray]:
        """{node id: (4, 4) T_w_c} of the anchor and the key-places."""
        return self.graph.poses()

    def frame_poses(self) -> dict[int, np.ndarray]:
        """{frame id: (4, 4) T_w_c} of every frame added, from the nodes' current estimate."""
        return frame_poses_from_nodes(self.graph.poses(), self.references_)
