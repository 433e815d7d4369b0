"""What accuracy a user asks for, ``etpo tune --accuracy SPEC``: parsed once, evaluated on a bracket.

A SPEC is a comma-separated list of requirements, one per state or output::

    x1<=0.01,x2<=0.02@T/2        worst guaranteed half-width of x1's and x2's bracket after T/2
    y1<=1.5@100                  worst half-width of the output bracket [C lower, C upper] after 100 s
    mean:x1<=0.005@T/4           the time average of x1's half-width over [T/4, T]

A name is ``x<i>`` / ``y<j>`` (1-based) or the plant's own state or output name; the settling time
is seconds, ``T`` or ``T/<k>`` (fractions of the scenario's horizon). An item without ``@TIME``
takes the last item's (so ``x1<=0.01,x2<=0.02@T/2`` asks both after ``T/2``); with none, 0. The half-width
``(upper - lower) / 2`` is what the bracket *guarantees*; the same statistic of ``|estimate - truth|``
scores a point estimate (:meth:`AccuracySpec.errors`), which guarantees nothing.

Pure: parsing and arithmetic on arrays only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from etpo.shared.errors import InputError
from etpo.shared.model import PositiveSystem

__all__ = ["AccuracySpec", "Requirement"]

_ITEM = re.compile(r"^(?:(?P<mean>mean):)?(?P<name>[A-Za-z_][A-Za-z0-9_]*)\s*<=\s*(?P<bound>[^@]+?)(?:@(?P<at>.+))?$")
_FRACTION = re.compile(r"^T(?:/(?P<k>[0-9.eE+-]+))?$")


@dataclass(frozen=True)
class Requirement:
    """One requirement: the half-width statistic of one state or output, after a settling time.

    Attributes
    ----------
    target : {"x", "y"}
        A state or an output.
    index : int
        0-based index of the state or output.
    bound : float
        The largest allowed value (``> 0``).
    settle : float
        The settling time: seconds, or a fraction of the horizon when :attr:`of_horizon`.
    of_horizon : bool
        :attr:`settle` is a fraction of the horizon (``T/2`` -> 0.5).
    mean : bool
        Time average instead of the worst value.
    label : str
        The name as the user wrote it (for messages and tables).
    """

    target: str
    index: int
    bound: float
    settle: float = 0.0
    of_horizon: bool = False
    mean: bool = False
    label: str = ""

    def settle_time(self, horizon: float) -> float:
        """The settling time in seconds for a scenario of ``horizon`` seconds."""
        return self.settle * horizon if self.of_horizon else self.settle

    @property
    def text(self) -> str:
        return self.render(f"{self.bound:g}")

    def render(self, bound: str) -> str:
        """The requirement as SPEC text with ``bound`` written for its bound (``x1<=B@T/2``)."""
        at = ("T" if self.settle == 1 else f"T/{1 / self.settle:g}") if self.of_horizon else f"{self.settle:g}"
        return f"{'mean:' if self.mean else ''}{self.label}<={bound}" + (f"@{at}" if self.settle else "")

    def statistic(self, t: np.ndarray, values: np.ndarray, horizon: float) -> float:
        """Worst (or mean) of ``values`` (one per time ``t``) over ``t >= settle``."""
        ts = self.settle_time(horizon)
        keep = t >= ts - 1e-12 * max(1.0, abs(ts))
        if not np.any(keep):
            raise InputError(f"accuracy {self.text}: settling time {ts:g} s is after the last time {t[-1]:g} s")
        tk, vk = t[keep], values[keep]
        if not self.mean:
            return float(np.max(vk))
        if tk.size < 2 or tk[-1] <= tk[0]:
            return float(np.mean(vk))
        return float(np.trapezoid(vk, tk) / (tk[-1] - tk[0]))


@dataclass(frozen=True)
class AccuracySpec:
    """Requirements that must all hold (:meth:`parse` reads the SPEC text)."""

    requirements: tuple[Requirement, ...]

    @property
    def text(self) -> str:
        return ",".join(r.text for r in self.requirements)

    def template(self, bound: str = "B") -> str:
        """The SPEC with every bound written as ``bound`` (a benchmark's levels fill it in)."""
        return ",".join(r.render(bound) for r in self.requirements)

    @classmethod
    def parse(
        cls, text: str, *, n: int, r: int, state_names: tuple[str, ...] = (), output_names: tuple[str, ...] = ()
    ) -> AccuracySpec:
        """Read ``text`` for a plant of ``n`` states and ``r`` outputs.

        Raises
        ------
        InputError
            One line naming the bad item: syntax, unknown name, a bound that is not a positive
            number, a bad settling time, or the same state or output twice.
        """
        if not isinstance(text, str) or not text.strip():
            raise InputError("--accuracy is empty: give e.g. x1<=0.01,x2<=0.02@T/2")
        items = [raw.strip() for raw in text.split(",")]
        matches = []
        for item in items:
            m = _ITEM.match(item)
            if m is None:
                raise InputError(f"--accuracy item {item!r}: expected [mean:]NAME<=BOUND[@TIME], e.g. x1<=0.01@T/2")
            matches.append(m)
        default_at = matches[-1]["at"]
        reqs: list[Requirement] = []
        for item, m in zip(items, matches, strict=True):
            target, index = _resolve(m["name"], item, n, r, state_names, output_names)
            bound = _number(m["bound"].strip(), item, "bound")
            if not bound > 0:
                raise InputError(f"--accuracy item {item!r}: the bound must be > 0, got {bound:g}")
            settle, frac = _settle(m["at"] if m["at"] is not None else default_at, item)
            reqs.append(Requirement(target, index, bound, settle, frac, m["mean"] is not None, m["name"]))
        seen = [(q.target, q.index, q.mean) for q in reqs]
        for k, key in enumerate(seen):
            if key in seen[:k]:
                raise InputError(f"--accuracy names {reqs[k].label} twice; give one requirement per state or output")
        return cls(tuple(reqs))

    @classmethod
    def for_system(cls, text: str, system: PositiveSystem) -> AccuracySpec:
        """:meth:`parse` for a :class:`~etpo.shared.model.PositiveSystem` (its sizes and names)."""
        return cls.parse(text, n=system.n, r=system.r, state_names=system.state_names, output_names=system.output_names)

    def with_bound(self, bound: float) -> AccuracySpec:
        """The same requirements, every bound set to ``bound`` (one accuracy level of a benchmark)."""
        return AccuracySpec(tuple(_replace_bound(q, bound) for q in self.requirements))

    def achieved(
        self, t: np.ndarray, upper: np.ndarray, lower: np.ndarray, C: np.ndarray, horizon: float
    ) -> tuple[float, ...]:
        """The guaranteed half-width statistic of every requirement for the bracket ``[lower, upper]`` at ``t``."""
        half_x = 0.5 * (np.asarray(upper) - np.asarray(lower))
        return self._stats(t, half_x, half_x @ np.asarray(C).T, horizon)

    def errors(
        self,
        t: np.ndarray,
        estimate: np.ndarray,
        C: np.ndarray,
        horizon: float,
        *,
        state: np.ndarray | None = None,
        output: np.ndarray | None = None,
    ) -> tuple[float, ...]:
        """The same statistic of a point estimate's error ``|estimate - truth|`` (no guarantee).

        The truth is the true ``state`` ``(N, n)``, or, when the state is unknown (a record), the
        measured ``output`` ``(N, r)``: then a state requirement scores ``inf``.
        """
        est = np.asarray(estimate, dtype=float)
        C = np.asarray(C, dtype=float)
        if state is not None:
            x = np.asarray(state, dtype=float)
            ex, ey = np.abs(est - x), np.abs((est - x) @ C.T)
        elif output is not None:
            ex, ey = np.full_like(est, np.inf), np.abs(est @ C.T - np.asarray(output, dtype=float))
        else:
            raise ValueError("errors() needs the true state or the measured output")
        return self._stats(t, ex, ey, horizon)

    def _stats(self, t: np.ndarray, vx: np.ndarray, vy: np.ndarray, horizon: float) -> tuple[float, ...]:
        t = np.asarray(t, dtype=float)
        return tuple(q.statistic(t, (vx if q.target == "x" else vy)[:, q.index], horizon) for q in self.requirements)

    def met(self, values: tuple[float, ...]) -> bool:
        """Whether ``values`` (from :meth:`achieved`) meet every bound."""
        return all(v <= q.bound for v, q in zip(values, self.requirements, strict=True))

    def worst_ratio(self, values: tuple[float, ...]) -> float:
        """``max_i value_i / bound_i``: at most 1 when met; how far off otherwise."""
        return max(v / q.bound for v, q in zip(values, self.requirements, strict=True))


def _replace_bound(q: Requirement, bound: float) -> Requirement:
    return Requirement(q.target, q.index, float(bound), q.settle, q.of_horizon, q.mean, q.label)


def _number(text: str, item: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"--accuracy item {item!r}: {what} {text!r} is not a number") from None
    if not np.isfinite(v):
        raise InputError(f"--accuracy item {item!r}: {what} must be finite, got {text!r}")
    return v


def _settle(at: str | None, item: str) -> tuple[float, bool]:
    if at is None:
        return 0.0, False
    at = at.strip()
    m = _FRACTION.match(at)
    if m is not None:
        k = 1.0 if m["k"] is None else _number(m["k"], item, "the divisor of T")
        if not k >= 1:
            raise InputError(f"--accuracy item {item!r}: T/k needs k >= 1 (a time inside the horizon), got {k:g}")
        return 1.0 / k, True
    s = _number(at, item, "the settling time")
    if s < 0:
        raise InputError(f"--accuracy item {item!r}: the settling time must be >= 0 s, got {s:g}")
    return s, False


def _resolve(
    name: str, item: str, n: int, r: int, state_names: tuple[str, ...], output_names: tuple[str, ...]
) -> tuple[str, int]:
    if name in state_names:
        return "x", state_names.index(name)
    if name in output_names:
        return "y", output_names.index(name)
    m = re.fullmatch(r"([xy])([0-9]+)", name)
    if m is not None:
        target, k = m[1], int(m[2])
        size = n if target == "x" else r
        if 1 <= k <= size:
            return target, k - 1
        what = "state" if target == "x" else "output"
        raise InputError(f"--accuracy item {item!r}: {name} is not a {what} of this plant ({target}1..{target}{size})")
    names = ", ".join([*state_names, *output_names])
    raise InputError(
        f"--accuracy item {item!r}: unknown name {name!r} (x1..x{n}, y1..y{r}" + (f", {names})" if names else ")")
    )
