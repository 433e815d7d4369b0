"""Code both etpo services use: models, plant files, designs, wire format, key expressions.

The pure-math modules here (``model``, ``three_tank``, ``event_law``, ``observer``,
``plant_sim``) import no network or telemetry library, so they are tested without one.
"""

import os as _os

# The matrices here are tiny (n of a few states). Multi-threaded BLAS on a loaded 2-core machine
# turned a 4x4 matrix exponential from 60 us into 8 ms; one thread is always faster at this size.
# setdefault keeps a user's explicit choice.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
