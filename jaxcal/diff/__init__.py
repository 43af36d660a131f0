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
- :func:`projection_difference` (:mod:`jaxcal.diff.compare`): two calibrations of one camera
  compared in projection after the best rotation, against their uncertainty (``docs/compare.md``).
- :func:`jaxcal.report.uncertainty.uncertainty_panel` (in the report package): its heat map.
See ``docs/differentiable.md``.

The names are loaded on first use (PEP 562): ``from jaxcal.diff import calibration_uncertainty``
imports the uncertainty module alone, not the hand-eye and stability machinery the other
modules build on, so a plain calibration does not pay for them.
"""

import importlib

_EXPORTS = {
    "compare": ("ProjectionDifference", "projection_difference"),
    "handeye": ("DiffHandEye", "DiffReprojection", "differentiable_handeye",
                "differentiable_refine_geometric", "differentiable_reprojection"),
    "implicit": ("CalibData", "DiffCalibration", "calibrate_from_data", "default_tie",
                 "differentiable_calibrate", "make_data", "reduced_information", "schur_solve"),
    "next_view": ("PlanState", "Reachable", "ViewPlan", "evaluate_views", "plan_next_view",
                  "plan_state", "random_reachable_poses", "worst_uncertainty"),
    "stable": ("KKTData", "StableKKT", "StablePolish", "polish_stable", "prepare_kkt",
               "stable_kkt"),
    "uncertainty": ("calibration_uncertainty", "projection_covariance",
                    "projection_covariance_boards", "projection_uncertainty", "uncertainty_map",
                    "uncertainty_summary"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    if name in _MODULE_OF:
        value = getattr(importlib.import_module(f"jaxcal.diff.{_MODULE_OF[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxcal.diff' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
