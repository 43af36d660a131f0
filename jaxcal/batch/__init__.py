"""Batched calibration: many cameras in one call, per-item status, compaction, sharding.

See ``docs/batch.md``. Entry point: :func:`calibrate_batch`; :func:`device_mesh` builds the
mesh that shards a batch over every device (and every process under ``jax.distributed``).
"""

from jaxcal.batch.calibrate import ROUND_STEPS, calibrate_batch, device_mesh
from jaxcal.batch.result import STATUSES, BatchItem, BatchResult

__all__ = [
    "ROUND_STEPS",
    "STATUSES",
    "BatchItem",
    "BatchResult",
    "calibrate_batch",
    "device_mesh",
]
