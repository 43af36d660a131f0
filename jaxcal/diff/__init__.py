"""Differentiable calibration: implicit gradients, projection uncertainty, next best view.

- :func:`differentiable_calibrate` (:mod:`jaxcal.diff.implicit`): the LM calibration with
  derivatives of every output w.r.t. its inputs, by the implicit function theorem.
- :func:`differentiable_handeye`, :func:`differentiable_reprojection`
  (:mod:`jaxcal.diff.handeye`): hand-eye refinement (SE(3) residuals, chain reprojection) with
  implicit gradients w.r.t. robot poses, camera poses, corners and the camera.
- :func:`polish_stable`, :func:`stable_kkt` (:mod:`jaxcal.diff.stable`): the certified-stable
  solve polished to its exact KKT point with the active constraints, differentiated there.
- :mod:`jaxcal.diff.uncertainty`: the parameter covariance propagated through ``project``.
- :mod:`jaxcal.diff.next_view`: the board pose that most lowers the worst uncertainty.
- :func:`jaxcal.report.uncertainty.uncertainty_panel` (in the report package): its heat map.
See ``docs/differentiable.md``.
"""

from jaxcal.diff.handeye import (
    DiffHandEye,
    DiffReprojection,
    differentiable_handeye,
    differentiable_refine_geometric,
    differentiable_reprojection,
)
from jaxcal.diff.implicit import (
    CalibData,
    DiffCalibration,
    calibrate_from_data,
    default_tie,
    differentiable_calibrate,
    make_data,
    reduced_information,
    schur_solve,
)
from jaxcal.diff.next_view import (
    PlanState,
    Reachable,
    ViewPlan,
    evaluate_views,
    plan_next_view,
    plan_state,
    random_reachable_poses,
    worst_uncertainty,
)
from jaxcal.diff.stable import (
    KKTData,
    StableKKT,
    StablePolish,
    polish_stable,
    prepare_kkt,
    stable_kkt,
)
from jaxcal.diff.uncertainty import (
    calibration_uncertainty,
    projection_covariance,
    projection_covariance_boards,
    projection_uncertainty,
    uncertainty_map,
    uncertainty_summary,
)

__all__ = [
    "CalibData",
    "DiffCalibration",
    "DiffHandEye",
    "DiffReprojection",
    "KKTData",
    "PlanState",
    "Reachable",
    "StableKKT",
    "StablePolish",
    "ViewPlan",
    "calibrate_from_data",
    "calibration_uncertainty",
    "default_tie",
    "differentiable_calibrate",
    "differentiable_handeye",
    "differentiable_refine_geometric",
    "differentiable_reprojection",
    "evaluate_views",
    "make_data",
    "plan_next_view",
    "plan_state",
    "polish_stable",
    "prepare_kkt",
    "projection_covariance",
    "projection_covariance_boards",
    "projection_uncertainty",
    "random_reachable_poses",
    "reduced_information",
    "schur_solve",
    "stable_kkt",
    "uncertainty_map",
    "uncertainty_summary",
    "worst_uncertainty",
]
