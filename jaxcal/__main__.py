"""``python -m jaxcal``: the ``jaxcal`` command (see :mod:`jaxcal.cli`)."""

import sys

from jaxcal.cli import main

sys.exit(main())
