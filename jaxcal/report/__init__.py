"""Calibration reports: PNG figures and an ``index.html`` (matplotlib, optional extra ``plot``).

``write_report(out_dir, calibration, observations_or_corner_set, panels=DEFAULT_PANELS)`` draws
the panel functions it is given; :data:`DEFAULT_PANELS` are this package's residuals, coverage
and distortion curve. The projection-uncertainty heat map
(:func:`jaxcal.report.uncertainty.uncertainty_panel`) is passed by callers that want it; it is
not imported here, so ``import jaxcal.report`` loads neither :mod:`jaxcal.diff` nor what that
loads. :func:`jaxcal.report.catalogue.calibration_panels` is the full set ``jaxcal calibrate``
draws (adding :mod:`~jaxcal.report.residual_maps`, :mod:`~jaxcal.report.stability`,
:mod:`~jaxcal.report.uncertainty`, :mod:`~jaxcal.report.undistorted`); ``embed=True`` makes
``index.html`` self-contained (figures as ``data:`` URIs). :mod:`jaxcal.report.handeye` is the
hand-eye report, :mod:`jaxcal.report.rig` the rig's; how to read every panel:
``docs/report.md``. matplotlib is imported only when a report is drawn; without it the report is
skipped with a message (``ReportResult.skipped``).
"""

from jaxcal.report.data import ReportData, make_report_data
from jaxcal.report.panels import DEFAULT_PANELS, Panel, PanelFn
from jaxcal.report.writer import ReportResult, write_report

__all__ = [
    "DEFAULT_PANELS",
    "Panel",
    "PanelFn",
    "ReportData",
    "ReportResult",
    "make_report_data",
    "write_report",
]
