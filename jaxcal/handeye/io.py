"""Reading hand-eye pose files (host-side).

CSV format of the KUKA hand-eye data set (``docs/file_formats.md``, "Reference data sets"):
optional ``#`` comment lines, a header, one row per pose with columns ``x_m, y_m, z_m, qx, qy,
qz, qw`` (metres; Hamilton unit quaternion, scalar last) plus optional key columns
(``pose_row``, ``image``). Robot files hold ``T_base_gripper``, camera files ``T_cam_target``;
rows are matched by ``pose_row`` when both files have it, else by order.
"""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from jaxcal._errors import InputError
from jaxcal.geometry import se3, so3

__all__ = ["read_pose_csv", "read_robot_camera", "POSE_COLUMNS"]

POSE_COLUMNS = ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")
QUATERNION_NORM_TOL = 1e-6  # |‖q‖ − 1| accepted in a file (quaternions are then normalised)


def read_pose_csv(path) -> tuple[np.ndarray, dict[str, list[str]]]:
    """Poses of a CSV file as ``(n, 4, 4)`` transforms and the non-pose columns.

    Args:
      path: the CSV file.

    Returns:
      ``(T, extra)``: ``T`` float64 ``(n, 4, 4)``; ``extra`` maps each other column (e.g.
      ``pose_row``, ``image``) to its string values.

    Raises:
      jaxcal.InputError: missing file or columns, a non-numeric value, a quaternion whose norm
        is not 1 (tolerance ``QUATERNION_NORM_TOL``), an empty file.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: expected a CSV pose file, no such file")
    with path.open(newline="") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    rows = list(csv.DictReader(lines))
    if not rows:
        raise InputError(f"{path}: expected a header and at least one pose row, found none")
    header = [h.strip() for h in rows[0].keys()]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: expected columns {list(POSE_COLUMNS)}, missing {missing}")
    vals = np.zeros((len(rows), 7))
    for i, row in enumerate(rows):
        if None in row:  # csv.DictReader puts the fields beyond the header under None
            raise InputError(f"{path}: row {i + 1}: {len(row[None])} more field(s) than the "
                             f"{len(header)} columns of the header")
        row = {k.strip(): v for k, v in row.items()}
        try:
            vals[i] = [float(row[c]) for c in POSE_COLUMNS]
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"{path}: row {i + 1}: expected numbers in {list(POSE_COLUMNS)}, received "
                f"{[row.get(c) for c in POSE_COLUMNS]}"
            ) from exc
    if not np.all(np.isfinite(vals)):
        bad = np.flatnonzero(~np.all(np.isfinite(vals), axis=1))
        raise InputError(f"{path}: expected finite values, row(s) {(bad + 1).tolist()} are not")
    q_xyzw = vals[:, 3:]
    norm = np.linalg.norm(q_xyzw, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_NORM_TOL)
    if bad.size:
        raise InputError(
            f"{path}: expected unit quaternions (qx, qy, qz, qw), row(s) {(bad + 1).tolist()} "
            f"have norm {norm[bad].round(6).tolist()}"
        )
    q_wxyz = q_xyzw[:, [3, 0, 1, 2]] / norm[:, None]
    T = np.asarray(se3.from_rotation_translation(so3.from_quaternion(q_wxyz), vals[:, :3]))
    extra = {
        k.strip(): [r[k] for r in rows] for k in rows[0].keys() if k.strip() not in POSE_COLUMNS
    }
    return T, extra


def unique_index(keys, where: str) -> dict:
    """``{key: position}`` of a column of keys (``None``, a key that could not be read, left
    out), or an :class:`InputError` naming the keys that appear more than once (a later row
    must not silently replace an earlier one)."""
    index: dict = {}
    for i, k in enumerate(keys):
        if k is not None:
            index.setdefault(k, i)
    present = [k for k in keys if k is not None]
    if len(index) != len(present):
        dup = sorted({str(k) for k in present if present.count(k) > 1})
        raise InputError(f"{where}: duplicate keys {dup[:10]}")
    return index


def read_robot_camera(robot_csv, camera_csv) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``T_base_gripper`` and ``T_cam_target`` from the two CSV files, matched row by row.

    Rows are matched by the ``pose_row`` column when both files have it, else by order.

    Returns:
      ``(T_base_gripper, T_cam_target, keys)``: ``(n, 4, 4)`` each and the pose keys.

    Raises:
      jaxcal.InputError: as :func:`read_pose_csv`; unmatched pose rows or different row counts.
    """
    Tb, eb = read_pose_csv(robot_csv)
    Tc, ec = read_pose_csv(camera_csv)
    if "pose_row" in eb and "pose_row" in ec:
        kb, kc = [k.strip() for k in eb["pose_row"]], [k.strip() for k in ec["pose_row"]]
        index_b = unique_index(kb, f"{robot_csv}: pose_row")
        unique_index(kc, f"{camera_csv}: pose_row")
        missing = [k for k in kc if k not in index_b]
        if missing:
            raise InputError(
                f"{camera_csv}: pose_row(s) {missing} have no robot pose in {robot_csv}"
            )
        order = [index_b[k] for k in kc]
        return Tb[order], Tc, kc
    if Tb.shape[0] != Tc.shape[0]:
        raise InputError(
            f"{robot_csv}, {camera_csv}: expected the same number of poses, received "
            f"{Tb.shape[0]} and {Tc.shape[0]}"
        )
    return Tb, Tc, [str(i + 1) for i in range(Tb.shape[0])]
