"""Test-wide settings."""

import os

# Tiny matrices: multi-threaded BLAS only adds contention on this 2-core machine (see etpo/__init__.py).
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
