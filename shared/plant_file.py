"""Plant and scenario files (TOML).

A plant file holds a ``[plant]`` table and optionally a ``[scenario]`` table::

    [plant]
    name = "academic"
    A = [[-1.0, 3.0], [0.0, -1.0]]
    C = [[1.0, 0.0]]
    # B = [[...]], state_names, output_names, input_names, *_units: optional

    [scenario]
    x0 = [1.2, 1.8]        # true initial state (sensor side)
    xhat0 = [2.0, 2.5]     # initial upper estimate (observer side), must dominate x0
    horizon = 10.0         # seconds of plant time
    # input: piecewise-constant u, {times = [t0, t1, ...], values = [[u(t0)], [u(t1)], ...]}

Instead of matrices, ``model = "three_tank"`` with a ``[three_tank]`` table of physical
parameters builds the paper's Example 2 by linearisation (:mod:`etpo.shared.three_tank`).
Every key is declared in :mod:`etpo.shared.plant_schema` (reference: docs/plant_file.md); an
unknown key or a value of the wrong kind is one line naming its path.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from etpo.shared.errors import InputError, ModelError
from etpo.shared.keys import validate_plant_id
from etpo.shared.model import PositiveSystem
from etpo.shared.plant_schema import InputTable, PlantDocument, PlantTable, ScenarioTable
from etpo.shared.predictor_model import PredictorModel
from etpo.shared.schema_base import validate_document, with_path
from etpo.shared.three_tank import TankParameters, sector_bounds, tank_model
from etpo.shared.uncertainty import Uncertainty

__all__ = [
    "InputSchedule",
    "PlantFile",
    "Scenario",
    "build_system",
    "load_plant_file",
    "parse_plant",
    "parse_vector",
    "read_toml",
]


@dataclass(frozen=True)
class InputSchedule:
    """A piecewise-constant known input: ``u(t) = values[k]`` for ``times[k] <= t < times[k+1]``.

    An autonomous plant has ``m = 0`` columns; before ``times[0]`` the first value holds.
    """

    times: np.ndarray
    values: np.ndarray

    @classmethod
    def constant(cls, value: Any, m: int) -> InputSchedule:
        v = np.asarray(value, dtype=float).reshape(1, m) if m else np.zeros((1, 0))
        return cls(np.array([0.0]), v)

    @classmethod
    def parse(cls, raw: Any, m: int) -> InputSchedule:
        """The schedule of ``scenario.input`` (a number, a list of ``m`` numbers, or ``{times, values}``)."""
        if raw is None:
            return cls.constant(np.zeros(m), m)
        if m == 0:
            raise InputError("scenario.input is given but the plant has no inputs (B is absent)")
        table = raw if isinstance(raw, InputTable) else validate_document(InputTable, raw, at=("scenario", "input"))
        times = np.asarray(table.times, dtype=float)
        vals = np.asarray(table.values, dtype=float)
        if vals.shape != (len(times), m):
            raise InputError(f"scenario.input.values must be {len(times)} rows of {m} numbers, got shape {vals.shape}")
        return cls(times, vals)

    @property
    def m(self) -> int:
        return int(self.values.shape[1])

    def at(self, t: float) -> np.ndarray:
        """``u(t)``."""
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        return self.values[max(k, 0)]

    def switch_times(self, t0: float, t1: float) -> list[float]:
        """Instants in ``(t0, t1)`` where ``u`` changes: propagation splits its steps there."""
        lo = int(np.searchsorted(self.times, t0, side="right"))  # the first time > t0
        hi = int(np.searchsorted(self.times, t1, side="left"))  # the first time >= t1
        return [float(t) for t in self.times[lo:hi]]

    def to_dict(self) -> dict[str, Any]:
        return {"times": self.times.tolist(), "values": self.values.tolist()}


@dataclass(frozen=True)
class Scenario:
    """Initial conditions, horizon and known input of one run."""

    x0: np.ndarray
    xhat0: np.ndarray
    xlow0: np.ndarray
    horizon: float
    input: InputSchedule

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "x0": self.x0.tolist(),
            "xhat0": self.xhat0.tolist(),
            "xlow0": self.xlow0.tolist(),
            "horizon": self.horizon,
        }
        if self.input.m:  # an autonomous plant has no input; writing an empty one would not load back
            out["input"] = self.input.to_dict()
        return out

    @classmethod
    def parse(
        cls, raw: dict[str, Any] | ScenarioTable, system: PositiveSystem, default_input: Any | None = None
    ) -> Scenario:
        """The scenario of ``system`` from a ``[scenario]`` table: defaults filled in, then everything checked."""
        table = raw if isinstance(raw, ScenarioTable) else validate_document(ScenarioTable, raw, at=("scenario",))
        n = system.n
        x0 = parse_vector(np.ones(n) if table.x0 is None else table.x0, "scenario.x0", n, nonneg=True)
        xhat0 = parse_vector(x0 * 2 + 1e-3 if table.xhat0 is None else table.xhat0, "scenario.xhat0", n, nonneg=True)
        xlow0 = parse_vector(np.zeros(n) if table.xlow0 is None else table.xlow0, "scenario.xlow0", n, nonneg=True)
        raw_input = table.input if table.input is not None else default_input
        scenario = cls(x0, xhat0, xlow0, float(table.horizon), InputSchedule.parse(raw_input, system.m))
        broken = scenario.start_violations()
        if broken:
            raise InputError(f"{broken[0]}; the bracket lower <= x <= upper would not hold from the start")
        return scenario

    def start_violations(self) -> list[str]:
        """Why ``xlow0 <= x0 <= xhat0`` fails (empty when it holds), first offending entry named."""
        found = []
        for label, low, high, low_name, high_name in (
            ("the upper estimate starts below the state", self.x0, self.xhat0, "x0", "xhat0"),
            ("the lower estimate starts above the state", self.xlow0, self.x0, "xlow0", "x0"),
        ):
            bad = np.flatnonzero(high < low)
            if bad.size:
                i = int(bad[0])
                found.append(
                    f"scenario.{high_name}[{i}] = {high[i]:g} < scenario.{low_name}[{i}] = {low[i]:g}: {label}"
                )
        return found

    def with_overrides(self, *, x0: Any = None, xhat0: Any = None, horizon: float | None = None) -> Scenario:
        """A copy with command-line overrides applied and validated."""
        n = len(self.x0)
        new_x0 = self.x0 if x0 is None else parse_vector(x0, "--x0", n, nonneg=True)
        new_xhat0 = self.xhat0 if xhat0 is None else parse_vector(xhat0, "--xhat0", n, nonneg=True)
        new_h = self.horizon
        if horizon is not None:
            if not np.isfinite(horizon) or horizon <= 0:
                raise InputError(f"--horizon must be a positive number of seconds, got {horizon}")
            new_h = float(horizon)
        return Scenario(new_x0, new_xhat0, self.xlow0, new_h, self.input)


@dataclass(frozen=True)
class PlantFile:
    """A loaded plant file: the validated system, its scenario, and where it came from."""

    system: PositiveSystem
    scenario: Scenario
    source: str
    tank: TankParameters | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    #: The declared ``[uncertainty]``; ``None`` when the plant is exactly known and noise-free.
    uncertainty: Uncertainty | None = None
    #: The declared ``[predictor]`` model (``predictor = "declared"``); ``None`` when not given.
    predictor: PredictorModel | None = None


def read_toml(path: str | Path, what: str = "file") -> dict[str, Any]:
    """Parse a TOML file or raise :class:`InputError` with the file name and the reason."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{what} {str(p)!r} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"{what} {str(p)!r} is a directory, not a file") from None
    except OSError as exc:
        raise InputError(f"cannot read {what} {str(p)!r}: {exc.strerror}") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{what} {str(p)!r} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{what} {str(p)!r} is not valid TOML: {exc}") from None


def parse_plant(raw: dict[str, Any], source: str = "<memory>", *, warn: bool = True) -> PlantFile:
    """Build a :class:`PlantFile` from a parsed TOML document (checked against :class:`PlantDocument`)."""
    doc = validate_document(PlantDocument, raw, source)
    tank: TankParameters | None = None
    default_input: Any = None
    plant = doc.plant.model_dump(exclude_none=True)
    try:
        box = _tank_box(doc)
    except ModelError as exc:
        raise ModelError(f"{source}: {exc}") from None
    if doc.three_tank is not None:
        try:
            tank = TankParameters.from_table(doc.three_tank.table())
        except ModelError as exc:
            raise ModelError(f"{source}: {exc}") from None
        A, B, u0 = tank_model(tank, interval=box is not None)
        for k, v in _TANK_DEFAULTS.items():
            plant.setdefault(k, v)
        plant["A"], plant["B"] = A.tolist(), B.tolist()
        default_input = [u0]
    system = build_system(plant, source, warn=warn)
    try:
        table = None if doc.uncertainty is None else doc.uncertainty.table()
        if tank is not None and table is not None and box is not None:
            # The nonlinear tanks as an interval model: sector bounds over the declared level box.
            A_lo, A_hi, _ = sector_bounds(tank, *box)
            table = {"A_lo": A_lo.tolist(), "A_hi": A_hi.tolist(), **table}
        uncertainty = None if table is None else Uncertainty.declare(system, table)
        scenario_table = doc.scenario
        if uncertainty is not None and uncertainty.x0_lo is not None and uncertainty.x0_hi is not None:
            # A real plant's x0 is unknown: the prior box, not a guess, is where the bracket starts.
            scenario_table = _start_from_box(scenario_table, uncertainty.x0_lo, uncertainty.x0_hi)
        scenario = Scenario.parse(scenario_table, system, default_input)
        predictor = None if doc.predictor is None else PredictorModel.declare(system, doc.predictor.model_dump())
    except InputError as exc:
        raise type(exc)(f"{source}: {exc}") from None
    return PlantFile(system, scenario, source, tank, raw, uncertainty, predictor)


def _tank_box(doc: PlantDocument) -> tuple[np.ndarray, np.ndarray] | None:
    """The level box ``(x_min, x_max)`` a three-tank plant declares in ``[uncertainty]``, if both are given."""
    if doc.three_tank is None or doc.uncertainty is None:
        return None
    ends = []
    for name in ("x_min", "x_max"):
        v = getattr(doc.uncertainty, name)
        if v is None:
            return None
        try:
            ends.append(np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy())
        except (TypeError, ValueError):
            raise ModelError(f"uncertainty.{name} must be a number or 3 numbers (one per tank), got {v!r}") from None
    return ends[0], ends[1]


def _start_from_box(table: ScenarioTable, lo: np.ndarray, hi: np.ndarray) -> ScenarioTable:
    """The scenario started from the prior box; an explicit ``xlow0``/``xhat0`` must equal its corner."""
    for name, corner, box_name in (("xlow0", lo, "x0_lo"), ("xhat0", hi, "x0_hi")):
        given = getattr(table, name)
        if given is not None and not np.array_equal(np.asarray(given, dtype=float), corner):
            raise InputError(
                f"scenario.{name} = {list(given)} differs from uncertainty.{box_name} = {corner.tolist()}: with a "
                f"prior box the bracket starts at the box; remove scenario.{name}"
            )
    x0 = table.x0 if table.x0 is not None else ((lo + hi) / 2).tolist()
    return table.model_copy(update={"xlow0": lo.tolist(), "xhat0": hi.tolist(), "x0": x0})


#: What a three-tank plant file may leave out: the paper measures the middle tank's level.
_TANK_DEFAULTS: dict[str, Any] = {
    "C": [[0.0, 1.0, 0.0]],
    "state_names": ["H1", "H2", "H3"],
    "state_units": ["m", "m", "m"],
    "input_names": ["u"],
    "input_units": ["m^3/s"],
    "output_units": ["m"],
}


def build_system(plant: dict[str, Any], source: str, *, warn: bool = True) -> PositiveSystem:
    """The :class:`PositiveSystem` of a checked ``[plant]`` table; its errors name ``plant.<key>``.

    Without ``name`` the plant is named after the file, which must then be a valid plant id.
    """
    plant = {k: v for k, v in plant.items() if k != "model"}
    if "name" not in plant:
        stem = Path(source).stem if source != "<memory>" else "plant"
        try:
            plant["name"] = validate_plant_id(stem)
        except InputError:
            raise InputError(
                f"{source}: plant.name is not given and the file name {stem!r} is not a valid plant id: "
                'set plant.name (1-64 letters, digits, "_", ".", "-")'
            ) from None
    try:
        return PositiveSystem.from_dict(plant, warn=warn)
    except ModelError as exc:
        raise ModelError(f"{source}: {with_path(str(exc), (), PlantTable, ('plant',))}") from None


def load_plant_file(path: str | Path, *, warn: bool = True) -> PlantFile:
    """Read and validate a plant file."""
    return parse_plant(read_toml(path, "plant file"), str(path), warn=warn)


def parse_vector(value: Any, name: str, n: int, *, nonneg: bool = False) -> np.ndarray:
    if isinstance(value, str):
        try:
            value = [float(s) for s in value.replace(";", ",").split(",") if s.strip()]
        except ValueError:
            raise InputError(f"{name} must be {n} comma-separated numbers, got {value!r}") from None
    try:
        v = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a list of {n} numbers, got {value!r}") from None
    if v.size != n:
        raise InputError(f"{name} must have {n} entries, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{name} must be finite, got {v.tolist()}")
    if nonneg and np.any(v < 0):
        raise InputError(f"{name} must be non-negative (a positive system's state), got {v.tolist()}")
    return v
