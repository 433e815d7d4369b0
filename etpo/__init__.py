"""etpo: event-triggered positive observers as networked services.

The command line lives in :mod:`etpo.cli`; the math and the services in the packages
``shared``, ``design_tool``, ``sensor_service`` and ``observer_service``.
"""

import os as _os

# The matrices here are tiny (n of a few states). Multi-threaded BLAS on a loaded 2-core machine
# turned a 4x4 matrix exponential from 60 us into 8 ms; one thread is always faster at this size.
# setdefault keeps a user's explicit choice.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")


__version__ = "0.1.0"
