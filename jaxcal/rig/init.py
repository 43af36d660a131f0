"""The start of a rig's joint fit: camera-to-camera poses from frames seen by both, averaged
robustly and chained along a spanning tree of the camera graph (host-side NumPy).

Each camera is first calibrated alone; every frame that cameras a and b both saw gives one
estimate of their relative pose, ``T_b_a = T_b_board · T_a_board⁻¹``. The estimates are
combined by their L1 (geodesic) median on SO(3) (Weiszfeld's algorithm on the rotation group,
Hartley, Aftab and Trumpf 2011, "L1 rotation averaging using the Weiszfeld algorithm", CVPR)
and the geometric median of the translations, so one badly estimated board pose cannot pull the
start. Cameras are linked to camera 0 along a maximum spanning tree of the graph whose edge
weights are the numbers of shared frames (Prim's algorithm): the start of each camera comes
from the best-observed chain. A frame's board pose in the reference frame comes from the
camera that saw most of its points.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jaxcal._errors import InputError
from jaxcal.geometry.so3 import exp_host as rotvec_to_matrix
from jaxcal.geometry.so3 import log_host as matrix_to_rotvec

WEISZFELD_ITERATIONS = 50


def camera_poses(theta: np.ndarray, R_base: np.ndarray, lay) -> tuple[np.ndarray, np.ndarray]:
    """(C, 3, 3) ``R_cam_ref`` and (C, 3) ``t_cam_ref`` from a rig's θ and start rotations
    (the host twin of :func:`jaxcal.rig.core.camera_pose`, ``lay`` its :class:`Layout`)."""
    C = len(lay.intr)
    R, t = np.tile(np.eye(3), (C, 1, 1)), np.zeros((C, 3))
    for c in range(1, C):
        e = lay.ext[c]
        R[c] = rotvec_to_matrix(theta[e : e + 3]) @ R_base[c]
        t[c] = theta[e + 3 : e + 6]
    return R, t


def _project_to_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_median(Rs: np.ndarray) -> np.ndarray:
    """The geodesic L1 median of rotations (K, 3, 3): Weiszfeld's iteration on SO(3) from the
    projected chordal mean (Hartley et al. 2011)."""
    R = _project_to_rotation(np.mean(Rs, axis=0))
    for _ in range(WEISZFELD_ITERATIONS):
        v = matrix_to_rotvec(Rs @ R.T)  # (K, 3) in the tangent space at R (left)
        d = np.linalg.norm(v, axis=-1)
        if np.all(d < 1e-12):
            break
        w = 1.0 / np.maximum(d, 1e-9)
        step = (w[:, None] * v).sum(axis=0) / w.sum()
        R = rotvec_to_matrix(step) @ R
        if np.linalg.norm(step) < 1e-13:
            break
    return R


def geometric_median(x: np.ndarray) -> np.ndarray:
    """The point (D,) minimising the sum of distances to the rows of ``x`` (K, D) (Weiszfeld)."""
    m = np.median(x, axis=0)
    for _ in range(WEISZFELD_ITERATIONS):
        d = np.linalg.norm(x - m, axis=-1)
        w = 1.0 / np.maximum(d, 1e-12)
        new = (w[:, None] * x).sum(axis=0) / w.sum()
        if np.linalg.norm(new - m) < 1e-15 * (1 + np.linalg.norm(m)):
            return new
        m = new
    return m


def spanning_tree(shared: np.ndarray) -> list[tuple[int, int]]:
    """Edges ``(parent, child)`` of a maximum spanning tree from camera 0 of the graph whose
    weights ``shared`` (C, C) count the frames two cameras both saw (0: no edge), in the order
    they are added (a parent comes before its children).

    Raises:
      InputError: a camera cannot be reached from camera 0.
    """
    C = shared.shape[0]
    inside = np.zeros(C, bool)
    inside[0] = True
    edges: list[tuple[int, int]] = []
    for _ in range(C - 1):
        w = np.where(inside[:, None] & ~inside[None, :], shared, 0)
        a, b = np.unravel_index(np.argmax(w), w.shape)
        if w[a, b] <= 0:
            lost = [int(c) for c in np.flatnonzero(~inside)]
            raise InputError(f"cameras {lost} share no frame with camera 0, directly or through "
                             "other cameras")
        edges.append((int(a), int(b)))
        inside[b] = True
    return edges


def start_poses(
    R_cam_board: Sequence[np.ndarray],
    t_cam_board: Sequence[np.ndarray],
    frame_index: Sequence[np.ndarray],
    n_points: Sequence[np.ndarray],
    n_frames: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start of the joint fit from every camera's own fit.

    Args:
      R_cam_board, t_cam_board: per camera (V_c, 3, 3), (V_c, 3), its views' board poses.
      frame_index: per camera (V_c,) the frame of each view.
      n_points: per camera (V_c,) the points of each view.
      n_frames: F.

    Returns:
      ``R_cam_ref (C, 3, 3)``, ``t_cam_ref (C, 3)`` (camera 0 the identity) and
      ``R_ref_board (F, 3, 3)``, ``t_ref_board (F, 3)``.
    """
    C = len(R_cam_board)
    pose = [dict(zip(map(int, idx), zip(R, t, strict=True), strict=True))
            for idx, R, t in zip(frame_index, R_cam_board, t_cam_board, strict=True)]
    shared = np.zeros((C, C), np.int64)
    for a in range(C):
        for b in range(C):
            if a != b:
                shared[a, b] = len(pose[a].keys() & pose[b].keys())
    R_cr = np.tile(np.eye(3), (C, 1, 1))
    t_cr = np.zeros((C, 3))
    for a, b in spanning_tree(shared):
        common = sorted(pose[a].keys() & pose[b].keys())
        # T_b_a = T_b_board · T_a_board⁻¹ per shared frame
        Rs = np.stack([pose[b][f][0] @ pose[a][f][0].T for f in common])
        R_ba = rotation_median(Rs)
        ts = np.stack([pose[b][f][1] - R_ba @ pose[a][f][1] for f in common])
        t_ba = geometric_median(ts)
        R_cr[b] = R_ba @ R_cr[a]
        t_cr[b] = R_ba @ t_cr[a] + t_ba
    R_rb = np.tile(np.eye(3), (n_frames, 1, 1))
    t_rb = np.tile(np.array([0.0, 0.0, 1.0]), (n_frames, 1))
    best = np.full(n_frames, -1)
    for c in range(C):
        for v, f in enumerate(map(int, frame_index[c])):
            if n_points[c][v] > best[f]:
                best[f] = n_points[c][v]
                R, t = pose[c][f]
                # T_ref_board = T_cam_ref⁻¹ · T_cam_board
                R_rb[f] = R_cr[c].T @ R
                t_rb[f] = R_cr[c].T @ (t - t_cr[c])
    return R_cr, t_cr, R_rb, t_rb
