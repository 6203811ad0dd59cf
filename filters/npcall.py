"""numpy's C matrix product without the ``__array_function__`` dispatch, for the hot paths.

``np.dot(a, b, out=c)`` first calls a Python dispatcher that looks for
``__array_function__`` overrides among its arguments; the filters pass plain ndarrays only,
so they call the C implementation behind it directly. It is the same function (results
bit for bit equal); the call costs ~0.3 us less, at about 17 products per IMU tick.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dot"]

dot = getattr(np.dot, "_implementation", np.dot)  # numpy < 1.25: the dispatcher itself
