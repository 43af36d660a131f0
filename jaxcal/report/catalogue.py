"""Which panels a report draws: :func:`calibration_panels`, everything ``jaxcal calibrate`` shows.

:data:`jaxcal.report.DEFAULT_PANELS` (residual scatter, coverage, distortion curve) stays
light: it needs neither :mod:`jaxcal.diff` nor :mod:`jaxcal.stability`. The full set adds the
residuals over the image and by region (:mod:`jaxcal.report.residual_maps`), the stability
certificate or diagnosis (:mod:`jaxcal.report.stability`), the projection uncertainty
(:mod:`jaxcal.report.uncertainty`) and, when the images are known, one undistorted image
(:mod:`jaxcal.report.undistorted`); those modules are imported when the function is called.
"""

from __future__ import annotations

from jaxcal.report.panels import DEFAULT_PANELS, PanelFn


def calibration_panels() -> tuple[PanelFn, ...]:
    """The panels of a calibration report, in page order (imports the heavier panel modules)."""
    from jaxcal.report.residual_maps import residual_cells_panel, residual_field_panel
    from jaxcal.report.stability import stability_panel
    from jaxcal.report.uncertainty import uncertainty_panel
    from jaxcal.report.undistorted import undistorted_image_panel

    return (*DEFAULT_PANELS, residual_field_panel, residual_cells_panel, stability_panel,
            uncertainty_panel, undistorted_image_panel)
