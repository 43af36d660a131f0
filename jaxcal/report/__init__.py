"""Calibration reports: PNG figures and an ``index.html`` (matplotlib, optional extra ``plot``).

``write_report(out_dir, calibration, observations_or_corner_set)`` draws every panel function
in :data:`DEFAULT_PANELS` (residuals, coverage, distortion curve); add a panel with
:func:`register_panel`. matplotlib is imported only when a report is drawn; without it the
report is skipped with a message (``ReportResult.skipped``).
"""

from jaxcal.report.data import ReportData, make_report_data
from jaxcal.report.panels import DEFAULT_PANELS, Panel, register_panel

from jaxcal.diff.panel import uncertainty_panel  # noqa: E402  (projection uncertainty heat map)

register_panel(uncertainty_panel)
from jaxcal.report.writer import ReportResult, write_report

__all__ = [
    "DEFAULT_PANELS",
    "Panel",
    "ReportData",
    "ReportResult",
    "make_report_data",
    "register_panel",
    "write_report",
]
