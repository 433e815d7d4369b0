"""The declared schema of a design file (written by ``etpo design -o``, read by every service).

It reuses the plant file's tables for ``[plant]``, ``[scenario]`` and the physical three-tank
parameters, and adds ``[design]`` (the gain and how it was made) and ``[event_law]``. Value
ranges of the event law are checked by :class:`~etpo.shared.design_file.EventLawConfig`, which
command-line flags build too, so they are stated once.
"""

from __future__ import annotations

from typing import Any, Literal

from etpo.shared.plant_schema import (
    MATRIX_TEXT,
    Matrix,
    PlantTable,
    PredictorTable,
    ScenarioTable,
    ThreeTankTable,
    UncertaintyTable,
)
from etpo.shared.schema_base import FiniteFloat, NonNegFloat, StrictTable, key

__all__ = ["DESIGN_TABLES", "DesignDocument", "DesignTable", "EventLawTable", "PhysicalTable"]


class DesignTable(StrictTable):
    """``[design]``: the observer gain and the record of how it was obtained."""

    id: str | None = key(
        "Content hash of plant, gain, event law and initial bracket; checked on load (a file without it, "
        "or edited after it was made, is refused)",
        default=None,
        default_text="required (a file without it is refused)",
        example='id = "3f2a9c0d1e4b5a6f"',
    )
    method: str = key(
        "How the gain was obtained: `lmi`, `lp` or `external`", default="external", example='method = "lmi"'
    )
    objective: str = key("`feasible` or `decay`", default="feasible", example='objective = "decay"')
    L: Matrix = key(
        "Observer gain, n x r, >= 0 (a flat list for one output)", example="L = [[0.9], [0.0]]", type_text=MATRIX_TEXT
    )
    certificate: dict[str, Any] = key(
        "The independent checks and their numbers, for the record (not read back)",
        default={},
        example="[design.certificate]",
    )


class EventLawTable(StrictTable):
    """``[event_law]``: when the sensor transmits (see docs/event_law.md)."""

    alpha: FiniteFloat = key("Threshold: the band's lower edge is `y_k / (1 + alpha)`; > 0", example="alpha = 0.3")
    beta: FiniteFloat = key("Weight: the band's upper edge is `beta y_k`; > 1", example="beta = 1.5")
    rule: Literal["positive", "paper"] = key(
        "`positive` keeps the bracket (fires on both edges); `paper` is the literal law", default="positive"
    )
    abs_threshold: NonNegFloat = key(
        "Absolute band term `delta`: widens both edges; needed when an output starts at 0 (else a Zeno cascade)",
        unit="output unit",
        default=0.0,
        example="abs_threshold = 1e-3",
    )
    min_inter_event: NonNegFloat = key(
        "Minimum time between events `tau_min` (a late event is not covered by the guarantee)",
        unit="s",
        default=0.0,
        example="min_inter_event = 0.05",
    )
    kind: Literal["relative", "absolute", "mixed", "predictive", "periodic"] = key(
        "Which band the law keeps (docs/event_law.md): the paper's `relative`, send-on-delta `absolute`, "
        "`mixed`, `predictive` (around the observer's prediction) or `periodic`",
        default="relative",
        example='kind = "predictive"',
    )
    rel: NonNegFloat = key(
        "`mixed`: relative half-width; the band is `y_k -/+ max(abs_threshold, rel |y_k|)`",
        default=0.0,
        example="rel = 0.05",
    )
    width: Literal["absolute", "relative"] = key(
        "`predictive`: the band around the prediction, `yhat -/+ abs_threshold` or the relative band of `yhat`",
        default="absolute",
        example='width = "absolute"',
    )
    period: NonNegFloat = key(
        "`periodic`: seconds between transmissions", unit="s", default=0.0, example="period = 1.0"
    )
    predictor: Literal["nominal", "model", "declared", "midpoint"] = key(
        "`predictive`: the band's centre, a point state corrected at each sample running the nominal model "
        "(`nominal`), the nominal model and the midpoint of the disturbance bounds (`model`) or the plant "
        "file's `[predictor]` model (`declared`), or the bracket's midpoint (`midpoint`)",
        default="nominal",
        example='predictor = "nominal"',
    )
    open_loop: bool | None = key(
        "Meet the driven bracket with the open-loop interval bracket at every sample and check "
        "(default: on for every law but `relative`; not for `periodic`)",
        default=None,
        default_text="the law's default",
        example="open_loop = true",
    )


class PhysicalTable(StrictTable):
    """``[physical]``: what the plant was derived from, so a sensor can run the nonlinear plant."""

    three_tank: ThreeTankTable | None = key("The three-tank parameters", default=None, default_text="none")


class DesignDocument(StrictTable):
    """A whole design file."""

    design: DesignTable = key("Gain and provenance", example="[design]")
    event_law: EventLawTable = key("Event-law parameters", example="[event_law]")
    plant: PlantTable = key("The resolved matrix model (a three-tank plant is stored linearised)", example="[plant]")
    scenario: ScenarioTable = key("The scenario it was designed for", default=ScenarioTable(), example="[scenario]")
    physical: PhysicalTable | None = key("Physical parameters", default=None, default_text="none")
    uncertainty: UncertaintyTable | None = key(
        "The declared bounds of an uncertain plant, explicit (the robust observer runs them)",
        default=None,
        default_text="none: the plant is exactly known",
    )
    predictor: PredictorTable | None = key(
        'The `predictive` law\'s declared model (`predictor = "declared"`), part of the design id',
        default=None,
        default_text="none",
    )


#: The tables of a design file that are not a plant file's, in the order the docs list them.
DESIGN_TABLES: tuple[tuple[str, type[StrictTable]], ...] = (
    ("[design]", DesignTable),
    ("[event_law]", EventLawTable),
    ("[physical]", PhysicalTable),
)
