"""jaxcal: camera and camera-robot calibration in JAX.

Importing jaxcal enables float64 in JAX (``jax_enable_x64``) and limits BLAS to one thread
unless ``OPENBLAS_NUM_THREADS`` or ``JAXCAL_BLAS_THREADS`` says otherwise (see ``_config``).
"""

from jaxcal import _config  # noqa: F401  (must run before anything creates an array)
from jaxcal._config import enable_compilation_cache
from jaxcal._errors import InputError, JaxcalWarning

__version__ = "0.1.0"

__all__ = ["InputError", "JaxcalWarning", "enable_compilation_cache", "__version__"]
