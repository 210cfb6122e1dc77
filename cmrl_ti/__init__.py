"""cmrl_ti: CMRL quadrotor navigation (collision-aware, memory-enhanced RL) on Taichi, CPU first.

Importing the package does no work beyond setting ``TI_SKIP_VERSION_CHECK`` so that Taichi, whenever it is
imported later, never phones home. The one ``ti.init`` lives in :mod:`cmrl_ti.runtime`.
"""

import os as _os

_os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

__version__ = "0.1.0"
