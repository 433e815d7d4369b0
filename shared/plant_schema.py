"""The declared schema of a plant file: its tables, their keys, units and defaults.

One model per TOML table (``[plant]``, ``[scenario]``, ``scenario.input``, ``[three_tank]``),
composed by :class:`PlantDocument`. The models check what a single table can tell: key names,
types, finiteness, signs, the plant name. What needs the built system (shapes against ``n``,
Metzler ``A``, ``xhat0 >= x0``) is checked where the system is built, by
:class:`~etpo.shared.model.PositiveSystem` and :mod:`etpo.shared.plant_file`. A later section
(``[uncertainty]``) is one more model and one more field of :class:`PlantDocument`.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import field_validator, model_validator

from etpo.shared.keys import validate_plant_id
from etpo.shared.schema_base import FiniteFloat, NonNegFloat, StrictTable, key

__all__ = [
    "PLANT_TABLES",
    "InputTable",
    "PlantDocument",
    "PlantTable",
    "PredictorTable",
    "RecordTable",
    "ScenarioTable",
    "ThreeTankTable",
    "UncertaintyTable",
    "UnitsTable",
]

#: A matrix: a list of rows of numbers (a single row may be written flat). Shapes, finiteness and
#: signs are checked by :class:`~etpo.shared.model.PositiveSystem`, not repeated here.
Matrix = Any
#: How the docs name a :data:`Matrix` key's type.
MATRIX_TEXT = "matrix: list of rows of numbers"
Names = list[str]

_CM = "cm (unless `units` says otherwise)"
_M = "m (unless `units` says otherwise)"


class PlantTable(StrictTable):
    """``[plant]``: the linear model ``xdot = A x + B u, y = C x`` and its labels."""

    name: str | None = key(
        "Plant id: names the plant's Zenoh keys (`etpo/<name>/y`); 1-64 letters, digits, `_ . -`",
        default=None,
        default_text="the file name without `.toml`",
        example='name = "academic"',
    )
    model: Literal["matrix", "three_tank"] = key(
        "How `A` and `B` are given: as matrices, or computed from the `[three_tank]` table",
        default="matrix",
        example='model = "three_tank"',
    )
    A: Matrix = key(
        'State matrix, n x n, Metzler (off-diagonal entries >= 0); required for `model = "matrix"`',
        unit="1/s",
        default=None,
        default_text="required (computed for three_tank)",
        type_text=MATRIX_TEXT,
        example="A = [[-1.0, 3.0], [0.0, -1.0]]",
    )
    B: Matrix = key(
        "Input matrix, n x m, >= 0; a flat list is one input's column",
        unit="state unit / (input unit s)",
        default=None,
        default_text="no inputs (m = 0)",
        type_text=MATRIX_TEXT,
        example="B = [[1.0], [0.0]]",
    )
    C: Matrix = key(
        "Output matrix, r x n, >= 0; a flat list is one output row",
        unit="output unit / state unit",
        default=None,
        default_text="required (three_tank: `[[0.0, 1.0, 0.0]]`)",
        type_text=MATRIX_TEXT,
        example="C = [[1.0, 0.0]]",
    )
    state_names: Names | None = key(
        "n distinct state names", default=None, default_text="`x1 .. xn`", example='state_names = ["x1", "x2"]'
    )
    output_names: Names | None = key(
        "r distinct output names", default=None, default_text="`y1 .. yr`", example='output_names = ["y1"]'
    )
    input_names: Names | None = key(
        "m distinct input names", default=None, default_text="`u1 .. um`", example='input_names = ["u"]'
    )
    state_units: Names | None = key(
        "n state units (shown in reports)", default=None, default_text="empty", example='state_units = ["m", "m"]'
    )
    output_units: Names | None = key(
        "r output units", default=None, default_text="empty", example='output_units = ["m"]'
    )
    input_units: Names | None = key(
        "m input units", default=None, default_text="empty", example='input_units = ["m^3/s"]'
    )

    @field_validator("name")
    @classmethod
    def _plant_id(cls, value: str | None) -> str | None:
        return value if value is None else validate_plant_id(value)

    @model_validator(mode="after")
    def _matrices_match_model(self) -> PlantTable:
        """A three-tank model's ``A`` and ``B`` are computed (a matrix model without ``A`` or ``C`` is
        refused by :meth:`PositiveSystem.from_dict <etpo.shared.model.PositiveSystem.from_dict>`)."""
        if self.model == "three_tank":
            given = [k for k in ("A", "B") if getattr(self, k) is not None]
            if given:
                raise ValueError(
                    f"a three_tank model computes {' and '.join(given)} from [three_tank]; remove "
                    f"{' and '.join('plant.' + k for k in given)}"
                )
        return self


class InputTable(StrictTable):
    """``scenario.input``: a known, piecewise-constant, non-negative input ``u(t)``."""

    times: list[FiniteFloat] = key(
        "Switching instants, strictly increasing; `u = values[k]` from `times[k]` on (the first also before)",
        unit="s",
        default=[0.0],
        min_length=1,
        example="times = [0.0, 5.0]",
    )
    values: list[list[NonNegFloat]] = key(
        "One row of m numbers >= 0 per entry of `times`",
        unit="input unit",
        min_length=1,
        example="values = [[1.0], [0.5]]",
    )

    @model_validator(mode="before")
    @classmethod
    def _short_forms(cls, data: Any) -> Any:
        """``input = 1.0`` or ``[1.0, 2.0]`` is a constant ``u``; ``values = [1.0, 0.5]`` with two times is one
        single-input row per time."""
        if isinstance(data, int | float) and not isinstance(data, bool):
            return {"values": [[data]]}
        if isinstance(data, list):
            return {"values": [data]}
        if isinstance(data, dict) and isinstance(data.get("values"), list):
            vals = data["values"]
            if vals and all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
                n_times = len(data.get("times", [0.0])) if isinstance(data.get("times", [0.0]), list) else 1
                data = {**data, "values": [[v] for v in vals] if n_times == len(vals) > 1 else [vals]}
        return data

    @model_validator(mode="after")
    def _rows_match_times(self) -> InputTable:
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise ValueError(f"times must be strictly increasing, got {self.times}")
        if len(self.values) != len(self.times):
            raise ValueError(f"values must have one row per time ({len(self.times)}), got {len(self.values)}")
        if len({len(row) for row in self.values}) > 1:
            raise ValueError("values rows must all have the same length (one number per input)")
        return self


class ScenarioTable(StrictTable):
    """``[scenario]``: initial conditions, horizon and known input of one run."""

    x0: list[NonNegFloat] | None = key(
        "True initial state (sensor side), n numbers >= 0",
        unit="state units",
        default=None,
        default_text="all ones",
        example="x0 = [1.2, 1.8]",
    )
    xhat0: list[NonNegFloat] | None = key(
        "Initial upper estimate (observer side), n numbers, each >= the matching `x0`",
        unit="state units",
        default=None,
        default_text="`2 x0 + 1e-3`",
        example="xhat0 = [2.0, 2.5]",
    )
    xlow0: list[NonNegFloat] | None = key(
        "Initial lower estimate, n numbers >= 0, each <= the matching `x0`",
        unit="state units",
        default=None,
        default_text="all zeros",
        example="xlow0 = [0.0, 0.0]",
    )
    horizon: FiniteFloat = key(
        "Length of the run in plant time, > 0", unit="s", default=10.0, gt=0, example="horizon = 10.0"
    )
    input: InputTable | None = key(
        "Known input: a number or a list of m numbers (constant), or a table `{times, values}` (see below)",
        unit="input unit",
        default=None,
        default_text="zeros (three_tank: the inflow that holds the model at its operating point)",
        type_text="number, list of m numbers, or table",
        example="input = {times = [0.0, 5.0], values = [[1.0], [0.0]]}",
    )


class UnitsTable(StrictTable):
    """``three_tank.units``: the length unit of a geometric or level entry."""

    a: Literal["cm", "m", "mm"] | None = key("unit of `a`", default=None, default_text="cm", example='a = "m"')
    b: Literal["cm", "m", "mm"] | None = key("unit of `b`", default=None, default_text="cm")
    c: Literal["cm", "m", "mm"] | None = key("unit of `c`", default=None, default_text="cm")
    w: Literal["cm", "m", "mm"] | None = key("unit of `w`", default=None, default_text="cm")
    R: Literal["cm", "m", "mm"] | None = key("unit of `R`", default=None, default_text="cm")
    H2max: Literal["cm", "m", "mm"] | None = key("unit of `H2max`", default=None, default_text="cm")
    H3max: Literal["cm", "m", "mm"] | None = key("unit of `H3max`", default=None, default_text="cm")
    H10: Literal["cm", "m", "mm"] | None = key("unit of `H10`", default=None, default_text="m")
    H20: Literal["cm", "m", "mm"] | None = key("unit of `H20`", default=None, default_text="m")
    H30: Literal["cm", "m", "mm"] | None = key("unit of `H30`", default=None, default_text="m")


class ThreeTankTable(StrictTable):
    """``[three_tank]``: the paper's Table 2, in its units (ranges are checked by ``TankParameters``)."""

    a: FiniteFloat = key("Width of tank 1's rectangular cross-section", unit=_CM, example="a = 25.0")
    b: FiniteFloat = key("Slope width of tank 2 (cross-section grows with the level)", unit=_CM, example="b = 34.8")
    c: FiniteFloat = key("Bottom width of tank 2", unit=_CM, example="c = 10.0")
    w: FiniteFloat = key("Depth of all tanks", unit=_CM, example="w = 3.5")
    R: FiniteFloat = key("Radius of tank 3's circular section, >= H3max", unit=_CM, example="R = 36.4")
    H2max: FiniteFloat = key("Height of tank 2", unit=_CM, example="H2max = 35.0")
    H3max: FiniteFloat = key("Height of tank 3", unit=_CM, example="H3max = 35.0")
    C1: FiniteFloat = key(
        "Valve coefficient of tank 1, > 0 (outflow `q1 = C1 H1^alpha1`)", unit="m^2.5/s", example="C1 = 1.0057e-4"
    )
    C2: FiniteFloat = key("Valve coefficient of tank 2, > 0", unit="m^2.5/s", example="C2 = 1.1963e-4")
    C3: FiniteFloat = key("Valve coefficient of tank 3, > 0", unit="m^2.5/s", example="C3 = 9.8008e-5")
    alpha1: FiniteFloat = key("Flow exponent of tank 1, in (0, 1]", example="alpha1 = 0.5")
    alpha2: FiniteFloat = key("Flow exponent of tank 2, in (0, 1]", example="alpha2 = 0.5")
    alpha3: FiniteFloat = key("Flow exponent of tank 3, in (0, 1]", example="alpha3 = 0.5")
    H10: FiniteFloat = key("Operating level of tank 1, > 0", unit=_M, example="H10 = 0.1425")
    H20: FiniteFloat = key("Operating level of tank 2, in (0, H2max]", unit=_M, example="H20 = 0.1007")
    H30: FiniteFloat = key("Operating level of tank 3, in (0, H3max]", unit=_M, example="H30 = 0.15")
    Q0: FiniteFloat = key("Steady pump inflow at the operating point, > 0", unit="m^3/s", example="Q0 = 3.7958e-5")
    K: list[FiniteFloat] = key(
        "The paper's state feedback `u = -K h` (recorded; etpo runs the plant at constant inflow)",
        unit="m^2/s",
        default=[0.0, 0.0, 0.0],
        min_length=3,
        max_length=3,
        example="K = [0.1983e-3, 0.0765e-3, 0.0496e-3]",
    )
    units: UnitsTable | None = key(
        "Length unit per geometric or level entry: `cm`, `m` or `mm`",
        default=None,
        default_text="cm for geometry, m for levels",
        example='units = {a = "m", H10 = "cm"}',
    )

    def table(self) -> dict[str, Any]:
        """The table as :meth:`etpo.shared.three_tank.TankParameters.from_table` reads it."""
        return self.model_dump(exclude_none=True)


Bound = Any
#: How the docs name a vector-or-scalar bound's type.
BOUND_TEXT = "number (every entry) or list of numbers"


class UncertaintyTable(StrictTable):
    """``[uncertainty]``: what is known about the real plant (all optional; default: exactly known)."""

    A_rel: NonNegFloat | None = key(
        "Relative half-width of the model interval: `A -/+ A_rel |A|` (off-diagonal lower bound clipped at 0)",
        default=None,
        default_text="0",
        example="A_rel = 0.05",
    )
    A_lo: Matrix = key(
        "Elementwise lower bound of the true `A`, n x n, Metzler; wins over `A_rel`",
        unit="1/s",
        default=None,
        default_text="`A` (or from `A_rel`)",
        type_text=MATRIX_TEXT,
        example="A_lo = [[-1.1, 2.8], [0.0, -1.1]]",
    )
    A_hi: Matrix = key(
        "Elementwise upper bound of the true `A`, n x n, Metzler",
        unit="1/s",
        default=None,
        default_text="`A` (or from `A_rel`)",
        type_text=MATRIX_TEXT,
        example="A_hi = [[-0.9, 3.2], [0.0, -0.9]]",
    )
    B_rel: NonNegFloat | None = key(
        "Relative half-width of the input matrix: `B -/+ B_rel |B|` (lower bound clipped at 0)",
        default=None,
        default_text="0",
        example="B_rel = 0.1",
    )
    B_lo: Matrix = key(
        "Elementwise lower bound of the true `B`, n x m, >= 0",
        default=None,
        default_text="`B`",
        type_text=MATRIX_TEXT,
        example="B_lo = [[0.9], [0.0]]",
    )
    B_hi: Matrix = key(
        "Elementwise upper bound of the true `B`, n x m",
        default=None,
        default_text="`B`",
        type_text=MATRIX_TEXT,
        example="B_hi = [[1.1], [0.0]]",
    )
    w_lo: Bound = key(
        "Lower bound of the additive disturbance `w(t)` in `x' = A x + B u + w`",
        unit="state unit / s",
        default=None,
        default_text="0",
        type_text=BOUND_TEXT,
        example="w_lo = [-0.01, 0.0]",
    )
    w_hi: Bound = key(
        "Upper bound of the disturbance",
        unit="state unit / s",
        default=None,
        default_text="0",
        type_text=BOUND_TEXT,
        example="w_hi = 0.01",
    )
    v_abs: Bound = key(
        "Absolute noise bound per output: `|v| <= v_abs + v_rel |y|` for `y_meas = C x + v`",
        unit="output unit",
        default=None,
        default_text="0",
        type_text=BOUND_TEXT,
        example="v_abs = 0.02",
    )
    v_rel: Bound = key(
        "Relative noise bound per output", default=None, default_text="0", type_text=BOUND_TEXT, example="v_rel = 0.01"
    )
    y_min: Bound = key(
        "Lower limit of the sensor's range per output; a reading at it proves only `y <= y_min`",
        unit="output unit",
        default=None,
        default_text="no limit",
        type_text=BOUND_TEXT,
        example="y_min = 0.0",
    )
    y_max: Bound = key(
        "Upper limit of the sensor's range per output; a reading at it proves only `y >= y_max`",
        unit="output unit",
        default=None,
        default_text="no limit",
        type_text=BOUND_TEXT,
        example="y_max = 10.0",
    )
    x0_lo: list[NonNegFloat] | None = key(
        "Prior box of the unknown initial state, lower corner (the bracket starts here; hashed into the design id)",
        unit="state units",
        default=None,
        default_text="none (`scenario.xlow0` is the start)",
        example="x0_lo = [0.0, 0.0]",
    )
    x0_hi: list[NonNegFloat] | None = key(
        "Prior box, upper corner (for example the tanks' heights)",
        unit="state units",
        default=None,
        default_text="none (`scenario.xhat0` is the start)",
        example="x0_hi = [10.0, 10.0]",
    )

    sample_period: NonNegFloat | None = key(
        "Period of the sensor's event monitor: the law is checked every `sample_period` s and the band is "
        "widened by a proven margin for what `y` can do in between (needs a finite `x_max`)",
        unit="s",
        default=None,
        default_text="0 (the exact, continuous monitor)",
        example="sample_period = 0.01",
    )
    x_min: Bound = key(
        "Lower end of the state's declared operating range (three_tank: with `x_max`, the level box whose "
        "sector bounds become the model interval, > 0)",
        unit="state units",
        default=None,
        default_text="0",
        type_text=BOUND_TEXT,
        example="x_min = [0.05, 0.05, 0.05]",
    )
    x_max: Bound = key(
        "Upper end of the state's declared operating range: the interval model is claimed only inside it, "
        "and a bracket whose lower edge leaves it withdraws the guarantee",
        unit="state units",
        default=None,
        default_text="no limit",
        type_text=BOUND_TEXT,
        example="x_max = [0.3, 0.3, 0.3]",
    )
    input_band: NonNegFloat | None = key(
        "The held input's band the disturbance bound covers: `w_lo`/`w_hi` include `-/+ B_hi input_band`, so the "
        "sensor may hold the transmitted input up to this far from the true one (hashed into the design id; "
        "`etpo fit --input-band` writes it, `etpo tune --replay` searches it)",
        unit="input unit",
        default=None,
        default_text="none (the plant file's `[record] input_band`, if any, is the covered band)",
        example="input_band = 1.0",
    )
    input_reference: Literal["held", "program"] | None = key(
        "What the input band is kept around: `held`, the last transmitted input; `program`, the `[scenario] "
        "input` schedule, a program both the sensor and the observer know (a designed excitation, a recipe), "
        "until a sample's input leaves it by more than `input_band` (then the held input). Hashed into the design id",
        default=None,
        default_text='"held"',
        example='input_reference = "program"',
    )

    def table(self) -> dict[str, Any]:
        """The given keys, as :meth:`etpo.shared.uncertainty.Uncertainty.declare` reads them."""
        return self.model_dump(exclude_none=True)


class PredictorTable(StrictTable):
    """``[predictor]``: the model a ``predictive`` law's point state runs under ``predictor = "declared"``,
    ``zeta' = J zeta + B u + c``. It only centres the band (validity never depends on it), so it need not
    lie inside the interval model; it is part of the design id."""

    J: Matrix = key(
        "State matrix of the prediction, n x n (any real matrix, e.g. a tangent linearisation)",
        unit="1/s",
        type_text=MATRIX_TEXT,
        example="J = [[-0.02, 0.0], [0.02, -0.03]]",
    )
    B: Matrix = key(
        "Input matrix of the prediction, n x m",
        unit="state unit / (input unit s)",
        default=None,
        default_text="`plant.B`",
        type_text=MATRIX_TEXT,
        example="B = [[0.05], [0.0]]",
    )
    c: list[FiniteFloat] | None = key(
        "Constant term of the prediction, n numbers (a tangent model's offset)",
        unit="state unit / s",
        default=None,
        default_text="zeros",
        example="c = [-0.01, 0.004]",
    )


class RecordTable(StrictTable):
    """``[record]``: which columns of a measurement record (CSV or Parquet) feed the plant, and how
    the sensor sends the input."""

    time: str = key("Column of the sample times (seconds, strictly increasing)", default="t_s", example='time = "t_s"')
    outputs: Names = key(
        "Columns of the r measured outputs, in the order of `C`'s rows",
        default=["y_V"],
        example='outputs = ["y_V"]',
    )
    inputs: Names = key(
        "Columns of the m known inputs, in the order of `B`'s columns (none: the scenario's input)",
        default=[],
        default_text="none",
        example='inputs = ["u_V"]',
    )
    input_band: NonNegFloat = key(
        "The sensor sends the input when an entry moves more than this from the last sent value "
        "(0: on every change); the held input's error enters the disturbance bound of `[uncertainty]`",
        unit="input unit",
        default=0.0,
        example="input_band = 0.25",
    )


class PlantDocument(StrictTable):
    """A whole plant file."""

    plant: PlantTable = key("The linear model", example="[plant]")
    scenario: ScenarioTable = key("Initial conditions, horizon, input", default=ScenarioTable(), example="[scenario]")
    three_tank: ThreeTankTable | None = key(
        'Physical parameters of the paper\'s three-tank plant (with `plant.model = "three_tank"`)',
        default=None,
        default_text="none",
        example="[three_tank]",
    )
    uncertainty: UncertaintyTable | None = key(
        "Model intervals, disturbance and noise bounds, sensor range and prior box of the real plant",
        default=None,
        default_text="none: the plant is exactly known and noise-free",
        example="[uncertainty]",
    )
    predictor: PredictorTable | None = key(
        'The model of the `predictive` law\'s point state under `predictor = "declared"` (written by `etpo fit`)',
        default=None,
        default_text="none: `declared` is refused",
        example="[predictor]",
    )
    record: RecordTable | None = key(
        "Column mapping of a measurement record of this plant (`etpo sensor --source replay`, "
        "`etpo simulate --replay`)",
        default=None,
        default_text="none: the flags or the defaults `t_s`, `y_V`",
        example="[record]",
    )

    @model_validator(mode="after")
    def _tank_table_matches_model(self) -> PlantDocument:
        if self.plant.model == "three_tank" and self.three_tank is None:
            raise ValueError("plant.model = 'three_tank' needs a [three_tank] table of physical parameters")
        if self.plant.model != "three_tank" and self.three_tank is not None:
            raise ValueError("a [three_tank] table is given but plant.model is 'matrix': add model = \"three_tank\"")
        return self


#: The tables of a plant file, in the order the docs list them (``(TOML header, model)``).
PLANT_TABLES: tuple[tuple[str, type[StrictTable]], ...] = (
    ("[plant]", PlantTable),
    ("[scenario]", ScenarioTable),
    ("scenario.input (table form)", InputTable),
    ("[three_tank]", ThreeTankTable),
    ("three_tank.units", UnitsTable),
    ("[uncertainty]", UncertaintyTable),
    ("[predictor]", PredictorTable),
    ("[record]", RecordTable),
)
