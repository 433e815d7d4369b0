"""Run by test_packaging_rules.py as ``pytest tests/_blas_probe.py``: numpy is imported here before etpo.

Only conftest.py (imported by pytest before this module) can have pinned BLAS threads by then.
"""

import ctypes
import os
from pathlib import Path

import numpy as np


def test_openblas_runs_the_pinned_thread_count() -> None:
    libs = sorted((Path(np.__file__).parent.parent / "numpy.libs").glob("libscipy_openblas*.so"))
    assert libs, "numpy is not linked with scipy-openblas here"
    threads = ctypes.CDLL(str(libs[0])).scipy_openblas_get_num_threads64_()
    assert threads == int(os.environ["OPENBLAS_NUM_THREADS"]) == 1
