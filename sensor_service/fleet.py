"""Many plants in one sensor process (``etpo sensor --plants N``): their ids, initial states, sources.

Plant ``k`` of ``N`` is ``<ID>-<k>`` and starts at ``x0 (1 - spread k / (N - 1))``: scaling the
scenario's state down keeps ``0 <= x0_k <= x0``, so a certified scenario (``xlow0 = 0``,
``x0 <= xhat0``) stays certified for every plant, and the plants differ from each other.

The plants of one design share one linear plant simulator, and with it one cache of matrix
exponentials and power stacks (``etpo.shared.propagation.AffineFlow``): the plants differ only in
their initial state, and the cache costs up to ~1 MB per distinct step, so a private one per
plant made a 500-plant sensor use 430 MB instead of ~110 MB. Sharing changes no number: the
cache holds what the same computation would give. The events are computed by one thread (the
sensor's lookahead), so the shared cache is never used concurrently.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from etpo.sensor_service.service import PlantSpec
from etpo.shared.design_file import Design
from etpo.shared.keys import validate_plant_id
from etpo.shared.plant_sim import LinearPlant
from etpo.shared.sensor_core import SampleSource

__all__ = ["fleet_ids", "fleet_specs", "fleet_x0"]


def fleet_ids(base: str, n: int) -> list[str]:
    """The plant ids of ``--plants N``: ``BASE-0`` ... ``BASE-<N-1>`` (one key chunk each)."""
    return [validate_plant_id(f"{base}-{k}") for k in range(n)]


def fleet_x0(x0: np.ndarray, k: int, n: int, spread: float) -> np.ndarray:
    """Initial state of plant ``k`` of ``n``: ``x0 (1 - spread k / (n - 1))``."""
    return np.asarray(x0, dtype=float) * (1.0 - spread * k / max(n - 1, 1))


class _SharedLinearSource(SampleSource):
    """A SampleSource whose linear plant is the one given (shared by the plants of a fleet)."""

    def __init__(self, design: Design, shared: LinearPlant, **options: Any) -> None:
        self._shared = shared
        super().__init__(design, **options)

    def _make_plant(self, kind: str) -> Any:
        # Stopgap until SampleSource can take a plant (reported to the lead): same class, shared cache.
        return self._shared if kind == "linear" else super()._make_plant(kind)


def fleet_specs(design: Design, base: str, n: int, spread: float, **options: Any) -> list[PlantSpec]:
    """The ``n`` plants of ``etpo sensor --plants n`` (``options`` as for :class:`SampleSource`)."""
    ids = fleet_ids(base, n)
    x0 = design.scenario.x0
    if options.get("plant", "linear") != "linear":
        return [
            PlantSpec(pid, SampleSource(design, x0=fleet_x0(x0, k, n, spread), **options)) for k, pid in enumerate(ids)
        ]
    sysm = design.system
    shared = LinearPlant(sysm.dense_A(), sysm.B, design.scenario.input)
    return [
        PlantSpec(pid, _SharedLinearSource(design, shared, x0=fleet_x0(x0, k, n, spread), **options))
        for k, pid in enumerate(ids)
    ]
