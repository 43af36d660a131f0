"""Multi-camera rig calibration and stereo products.

:func:`calibrate_rig` calibrates N cameras jointly (every intrinsic, every camera pose relative
to camera 0, every board pose); :class:`RigCalibration` holds the result and reads and writes
``rig.json``. See ``docs/rig.md``.
"""

from jaxcal.rig.calibrate import calibrate_rig
from jaxcal.rig.result import RigCalibration, read_rig_json, write_rig_json

__all__ = ["RigCalibration", "calibrate_rig", "read_rig_json", "write_rig_json"]
