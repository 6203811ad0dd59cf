"""Test-session set-up: one thread per numeric library, so a loaded machine slows the
suite down in proportion instead of thrashing.

The environment variables must be set before numpy / scipy / onnxruntime load their
thread pools, so they are set at import of this file (pytest imports it before any test
module). The values are forced, not defaulted: a developer's ``OMP_NUM_THREADS=8`` would
otherwise oversubscribe two cores shared with other jobs. If ``threadpoolctl`` happens to be
installed (it is not a dependency), pools already loaded are limited as well.
"""

from __future__ import annotations

import os

import pytest

THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)
for _name in THREAD_VARIABLES:
    os.environ[_name] = "1"

try:  # optional: limits pools a plugin may have loaded before this file
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - not a dependency
    pass
else:  # pragma: no cover
    threadpool_limits(limits=1)


@pytest.fixture(scope="session")
def soiptd_classifier():
    """The shipped SOIPTD classifier, loaded once for the session (it is read-only)."""
    from dynest.identification.classifier import Classifier

    return Classifier.load()
