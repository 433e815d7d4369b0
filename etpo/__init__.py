"""etpo: event-triggered positive observers as networked services.

The command line lives in :mod:`etpo.cli`; the math and the services in the packages
``shared``, ``design_tool``, ``sensor_service`` and ``observer_service``.
"""

import os as _os

#: The one place BLAS threads are pinned. The matrices here are tiny (n of a few states), and
#: multi-threaded BLAS on a loaded 2-core machine turned a 4x4 matrix exponential from 60 us into
#: 8 ms; one thread is always faster at this size. Importing any ``etpo.*`` module runs this first;
#: OpenBLAS reads the variable once, when numpy loads, so it holds where etpo is imported before
#: numpy: the ``etpo`` command, ``python -m etpo``, the tests (conftest.py). Child processes inherit
#: the environment. setdefault keeps a user's explicit choice.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in BLAS_THREAD_VARIABLES:
    _os.environ.setdefault(_var, "1")


__version__ = "0.1.0"
