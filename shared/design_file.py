"""Design files: everything the sensor and the observer need to run, and its content hash.

A design file is TOML written by ``etpo design -o DESIGN.toml``::

    [design]
    id = "3f2a..."              # content hash (see :attr:`Design.design_id`), checked on load
    method = "lmi"              # or "lp"
    objective = "decay"         # or "feasible"
    L = [[0.9], [0.0]]          # n rows of r gains
    [design.certificate]        # the independent checks and their numbers (informative)
    [event_law]
    alpha = 0.3
    beta = 1.5
    rule = "positive"           # or "paper" (the literal law, see docs/event_law.md)
    abs_threshold = 0.0         # optional absolute band term (noise guard)
    min_inter_event = 0.0       # optional minimum inter-event time in seconds
    kind = "relative"           # or "absolute", "mixed", "predictive", "periodic" (etpo.shared.laws)
    rel = 0.0                   # mixed: relative half-width (half-width max(abs_threshold, rel |y_k|))
    width = "absolute"          # predictive: the band's width around yhat, "absolute" or "relative"
    period = 0.0                # periodic: seconds between transmissions
    [plant]                     # the matrix model, resolved (a three-tank file is linearised)
    [scenario]                  # x0, xhat0, xlow0, horizon, input
    [physical.three_tank]       # optional: the physical parameters a three-tank plant came from
    [uncertainty]               # optional: the declared bounds the robust observer runs (explicit)
    [predictor]                 # optional: the predictive law's declared model J, B, c

Every key is declared in :mod:`etpo.shared.design_schema` (reference: docs/plant_file.md).
The design id hashes everything the observer's guarantee depends on: the plant matrices, the gain,
the event law with its kind and parameters, the initial bracket ``xlow0 <= x(0) <= xhat0`` (for an
uncertain plant the prior box, which it equals), the declared bounds and, for a plant with inputs,
the input schedule. Two services that hold designs with different ids would disagree about what a
sample means, so they refuse to talk. The true initial state ``x0`` and the horizon are not part of
the id: they are the sensor's, per run (the observer takes the horizon from the sensor's START).
A design file must carry its id: a file without one is refused, as is a file whose id does not
match its content (edited after it was made).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from etpo.shared.design_schema import DesignDocument, EventLawTable
from etpo.shared.errors import DesignError, InputError
from etpo.shared.laws import KINDS, PREDICTORS, WIDTHS
from etpo.shared.model import PositiveSystem, as_matrix
from etpo.shared.plant_file import Scenario, build_system, read_toml
from etpo.shared.predictor_model import PredictorModel
from etpo.shared.schema_base import validate_document, with_path
from etpo.shared.uncertainty import Uncertainty

__all__ = ["RULES", "Design", "EventLawConfig", "load_design", "save_design"]

#: Event-law variants: "positive" also fires when y_i would exceed beta*y_i(t_k) (keeps eps >= 0);
#: "paper" is the paper's literal law, which fires only on the lower edge.
RULES = ("positive", "paper")


@dataclass(frozen=True)
class EventLawConfig:
    """Parameters of the event law.

    Parameters
    ----------
    alpha : float
        Threshold parameter, ``alpha > 0``. The lower edge of the band is ``y_k / (1 + alpha)``.
    beta : float
        Weight, ``beta > 1``. The upper edge of the band is ``beta * y_k``.
    rule : {"positive", "paper"}
    abs_threshold : float
        ``delta >= 0``: widens the band by ``delta`` on both sides (noise and near-zero guard); the
        half-width of the ``absolute`` law and of a ``predictive`` band of ``absolute`` width.
    min_inter_event : float
        ``tau_min >= 0`` seconds: no event fires sooner than this after the previous one.
    kind : {"relative", "absolute", "mixed", "predictive", "periodic"}
        Which band the law keeps (:mod:`etpo.shared.laws`); ``relative`` is the paper's.
    rel : float
        The ``mixed`` law's relative half-width, ``> 0`` there (0 otherwise).
    width : {"absolute", "relative"}
        The ``predictive`` law's width around the prediction (``relative`` uses ``alpha``, ``beta``).
    period : float
        The ``periodic`` law's period in seconds, ``> 0`` there (0 otherwise).
    predictor : {"nominal", "model", "declared", "midpoint"}
        The ``predictive`` law's predictor (:data:`etpo.shared.laws.PREDICTORS`): a point state running
        the nominal model, corrected by each sample (default), the same point state under the nominal model
        and the disturbance bounds' midpoint, or the bracket's midpoint.
    open_loop : bool or None
        Carry the open-loop interval bracket alongside the driven one and meet them at every sample
        and check; ``None``: the law's default (on for every law but ``relative``; not a parameter of
        ``periodic``, whose bracket is the open-loop one).

    Notes
    -----
    :meth:`to_dict` writes ``kind`` and its parameters only for a law other than ``relative``, so a
    relative law's table, and the design id that hashes it, are what they were before laws had kinds.
    """

    alpha: float
    beta: float
    rule: str = "positive"
    abs_threshold: float = 0.0
    min_inter_event: float = 0.0
    kind: str = "relative"
    rel: float = 0.0
    width: str = "absolute"
    period: float = 0.0
    predictor: str = "nominal"
    open_loop: bool | None = None

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "abs_threshold", "min_inter_event", "rel", "period"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not np.isfinite(v):
                raise InputError(f"{name} must be a finite number, got {v!r}")
        if self.alpha <= 0:
            raise InputError(f"alpha must be > 0, got {self.alpha}")
        if self.beta <= 1:
            raise InputError(f"beta must be > 1, got {self.beta}")
        if self.rule not in RULES:
            raise InputError(f"rule must be one of {', '.join(RULES)}, got {self.rule!r}")
        if self.abs_threshold < 0:
            raise InputError(f"abs_threshold must be >= 0, got {self.abs_threshold}")
        if self.min_inter_event < 0:
            raise InputError(f"min_inter_event must be >= 0, got {self.min_inter_event}")
        self._check_kind()

    def _check_kind(self) -> None:
        kind = self.kind
        if kind not in KINDS:
            raise InputError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        if self.width not in WIDTHS:
            raise InputError(f"width must be one of {', '.join(WIDTHS)}, got {self.width!r}")
        if self.predictor not in PREDICTORS:
            raise InputError(f"predictor must be one of {', '.join(PREDICTORS)}, got {self.predictor!r}")
        if self.open_loop is not None and not isinstance(self.open_loop, bool):
            raise InputError(f"open_loop must be true or false, got {self.open_loop!r}")
        if kind == "periodic" and self.open_loop is not None:
            raise InputError("open_loop is not a parameter of the periodic law (its bracket is the open-loop one)")
        if self.rel < 0 or self.period < 0:
            raise InputError(f"rel and period must be >= 0, got rel {self.rel}, period {self.period}")
        if kind != "relative" and self.rule != "positive":
            raise InputError(f"rule {self.rule!r} belongs to the relative law; the {kind} law keeps both edges")
        needs = {
            "absolute": ("abs_threshold", self.abs_threshold > 0),
            "mixed": ("rel", self.rel > 0),
            "periodic": ("period", self.period > 0),
            "predictive": ("abs_threshold", self.width == "relative" or self.abs_threshold > 0),
        }
        if kind in needs and not needs[kind][1]:
            raise InputError(f"the {kind} law needs {needs[kind][0]} > 0")
        extra = [
            name
            for name, used in (
                ("rel", kind == "mixed"),
                ("period", kind == "periodic"),
                ("width", kind == "predictive"),
                ("predictor", kind == "predictive"),
            )
            if not used and getattr(self, name) != _LAW_DEFAULTS[name]
        ]
        if extra:
            raise InputError(f"{', '.join(extra)} is not a parameter of the {kind} law")

    @property
    def gamma(self) -> float:
        """The paper's threshold coefficient ``alpha*beta + beta - 1``."""
        return self.alpha * self.beta + self.beta - 1.0

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "alpha": float(self.alpha),
            "beta": float(self.beta),
            "rule": self.rule,
            "abs_threshold": float(self.abs_threshold),
            "min_inter_event": float(self.min_inter_event),
        }
        if self.kind != "relative":  # a relative law keeps the table (and the design id) it always had
            out["kind"] = self.kind
            out.update({k: getattr(self, k) for k, v in _LAW_DEFAULTS.items() if getattr(self, k) != v})
        if self.kind == "predictive":  # always: a midpoint-era predictive id never matches a model one
            out["predictor"] = self.predictor
        if self.open_loop is not None and self.open_loop != (self.kind != "relative"):
            out["open_loop"] = bool(self.open_loop)
        return out

    @property
    def summary(self) -> str:
        """The law in a few words, for messages: ``predictive (absolute width, delta 0.05)``."""
        parts = {
            "relative": f"alpha {self.alpha:g}, beta {self.beta:g}, delta {self.abs_threshold:g}",
            "absolute": f"delta {self.abs_threshold:g}",
            "mixed": f"delta {self.abs_threshold:g}, rel {self.rel:g}",
            "predictive": f"{self.predictor} predictor, {self.width} width, delta {self.abs_threshold:g}"
            + (f", alpha {self.alpha:g}, beta {self.beta:g}" if self.width == "relative" else ""),
            "periodic": f"period {self.period:g} s",
        }
        opened = (
            "" if self.open_loop is None or self.kind == "periodic" else f", open_loop {str(self.open_loop).lower()}"
        )
        return f"{self.kind} ({parts[self.kind]}{opened})"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EventLawConfig:
        """The law of an ``[event_law]`` table (keys checked by :class:`EventLawTable`, ranges here)."""
        return cls.from_table(validate_document(EventLawTable, d, at=("event_law",)))

    @classmethod
    def from_table(cls, table: EventLawTable) -> EventLawConfig:
        """The law of a checked ``[event_law]`` table; a range error names ``event_law.<key>``."""
        try:
            return cls(**table.model_dump(exclude_none=True))
        except InputError as exc:
            raise InputError(with_path(str(exc), (), EventLawTable, ("event_law",))) from None


#: Defaults of the kind-specific parameters (left out of :meth:`EventLawConfig.to_dict` when unchanged).
_LAW_DEFAULTS: dict[str, Any] = {"rel": 0.0, "width": "absolute", "period": 0.0, "predictor": "nominal"}


@dataclass(frozen=True, eq=False)
class Design:
    """A certified observer design plus the scenario it was made for.

    Attributes
    ----------
    system : PositiveSystem
    scenario : Scenario
    law : EventLawConfig
    L : (n, r) ndarray
        Observer gain, ``L >= 0``.
    method, objective : str
        How the gain was obtained (``"lmi"``/``"lp"``/``"external"``; ``"feasible"``/``"decay"``).
    certificate : dict
        The independent checks (see ``etpo.design_tool.certificate``), kept for the record.
    physical : dict
        Physical parameters the plant was derived from (``{"three_tank": {...}}`` in the
        paper's units), so a sensor can run the nonlinear plant; not part of the design id.
    uncertainty : Uncertainty or None
        The declared bounds when the plant needs the robust observer (``None``: exactly known);
        part of the design id.
    predictor : PredictorModel or None
        The declared ``[predictor]`` model a ``predictive`` law runs under ``predictor = "declared"``
        (``None``: not declared, ``declared`` is refused); part of the design id.
    """

    system: PositiveSystem
    scenario: Scenario
    law: EventLawConfig
    L: np.ndarray
    method: str = "external"
    objective: str = "feasible"
    certificate: dict[str, Any] = field(default_factory=dict)
    physical: dict[str, Any] = field(default_factory=dict)
    uncertainty: Uncertainty | None = None
    predictor: PredictorModel | None = None

    def __post_init__(self) -> None:
        n, r = self.system.n, self.system.r
        L = np.asarray(self.L, dtype=float)
        if L.ndim != 2 and L.size == n * r:
            L = L.reshape(n, r)  # a flat gain list for a single-output plant
        object.__setattr__(self, "L", as_matrix(L, "L", rows=n, cols=r))
        if self.law.kind == "predictive" and self.law.predictor == "declared" and self.predictor is None:
            raise DesignError(
                'event_law.predictor = "declared" needs a [predictor] table (J, B, c) in the plant file '
                "(`etpo fit` writes one)"
            )

    @cached_property
    def design_id(self) -> str:
        """First 16 hex digits of the SHA-256 of the plant, gain, event law, initial bracket, declared
        bounds, declared predictor model and, for a plant with inputs, the scenario's input schedule
        (canonical JSON; with a sampled margin also the largest input it covers). Computed once per
        design (the design is frozen; every new plant of an observer asks)."""
        sysd = self.system.to_dict()
        payload = {
            "A": sysd["A"],
            "B": sysd["B"],
            "C": sysd["C"],
            "L": self.L.tolist(),
            "law": self.law.to_dict(),
            # The observer starts every session at this bracket: a copy started elsewhere (xhat0 below the
            # state) would publish broken estimates marked guaranteed, so it must not share the id.
            "xhat0": self.scenario.xhat0.tolist(),
            "xlow0": self.scenario.xlow0.tolist(),
        }
        if self.system.m:
            # The observer assumes the scenario's input schedule: a sensor driving another input must not
            # share its id (an autonomous plant declares no input and keeps the id it always had).
            payload["input"] = self.scenario.input.to_dict()
        if self.predictor is not None:
            payload["predictor"] = self.predictor.to_dict()
        if self.uncertainty is not None:
            payload["uncertainty"] = self.uncertainty.to_dict()
            if self.uncertainty.sample_period > 0:
                # The sampled margin is proven for inputs up to the scenario's largest: part of the bounds.
                payload["u_max"] = self.scenario.input.values.max(axis=0).tolist() if self.system.m else []
        blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def with_law(self, **changes: Any) -> Design:
        """A copy with event-law fields changed (``rule=``, ``abs_threshold=`` ...)."""
        return replace(self, law=replace(self.law, **changes))

    def with_scenario(self, scenario: Scenario) -> Design:
        return replace(self, scenario=scenario)

    def to_dict(self) -> dict[str, Any]:
        return {
            "design": {
                "id": self.design_id,
                "method": self.method,
                "objective": self.objective,
                "L": self.L.tolist(),
                "certificate": _tomlable(self.certificate),
            },
            "event_law": self.law.to_dict(),
            "plant": self.system.to_dict(),
            "scenario": self.scenario.to_dict(),
            **({"physical": _tomlable(self.physical)} if self.physical else {}),
            **({"uncertainty": self.uncertainty.to_dict()} if self.uncertainty is not None else {}),
            **({"predictor": self.predictor.to_dict()} if self.predictor is not None else {}),
        }


def save_design(design: Design, path: str | Path) -> None:
    """Write ``design`` as TOML (atomically: a crash never leaves half a file)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(tomli_w.dumps(design.to_dict()))
        tmp.replace(p)
    except OSError as exc:
        raise InputError(f"cannot write design file {str(p)!r}: {exc.strerror}") from None


def load_design(path: str | Path) -> Design:
    """Read a design file, check it against :class:`DesignDocument`, rebuild everything, and check its id."""
    raw = read_toml(path, "design file")
    src = str(path)
    for table in ("design", "event_law", "plant"):
        if table not in raw:
            hint = " (is this a plant file? make a design with `etpo design`)" if "plant" in raw else ""
            raise DesignError(f"{src}: not a design file, no [{table}] table{hint}")
    doc = validate_document(DesignDocument, raw, src)
    if doc.plant.model != "matrix":
        raise DesignError(f"{src}: a design file holds the resolved matrix model; remove plant.model")
    system = build_system(doc.plant.model_dump(exclude_none=True), src, warn=False)
    try:
        scenario = Scenario.parse(doc.scenario, system)
        L = as_matrix(doc.design.L, "design.L", rows=system.n, cols=system.r)
        law = EventLawConfig.from_table(doc.event_law)
    except InputError as exc:
        raise type(exc)(f"{src}: {exc}") from None
    physical = raw.get("physical", {})
    try:
        uncertainty = None if doc.uncertainty is None else Uncertainty.declare(system, doc.uncertainty.table())
        predictor = None if doc.predictor is None else PredictorModel.declare(system, doc.predictor.model_dump())
    except InputError as exc:
        raise type(exc)(f"{src}: {exc}") from None
    design = Design(
        system,
        scenario,
        law,
        L,
        doc.design.method,
        doc.design.objective,
        dict(doc.design.certificate),
        dict(physical),
        uncertainty,
        predictor,
    )
    stored = doc.design.id
    if stored is None:
        raise DesignError(
            f"{src}: no design id (design.id): the file cannot be checked against its content; run `etpo design` again"
        )
    if stored != design.design_id:
        raise DesignError(
            f"{src}: design id {stored} does not match its content ({design.design_id}); the file was edited "
            "after it was made: run `etpo design` again"
        )
    return design


def _tomlable(obj: Any) -> Any:
    """TOML has no null: drop None values, convert numpy scalars and arrays."""
    if isinstance(obj, dict):
        return {str(k): _tomlable(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list | tuple):
        return [_tomlable(v) for v in obj if v is not None]
    if isinstance(obj, np.ndarray):
        return _tomlable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return obj
