"""What the user declares about a real plant: model intervals, disturbance, noise, sensor range, prior box.

The observer's guarantee holds for every plant ``x' = A x + B u + w`` with ``A_lo <= A <= A_hi``,
``B_lo <= B <= B_hi``, ``w_lo <= w(t) <= w_hi``, measured as ``y = C x + v`` with
``|v| <= v_abs + v_rel |y|`` inside the sensor's range ``[y_min, y_max]``, started anywhere in the
prior box ``x0_lo <= x(0) <= x0_hi``, while the state stays in its declared operating range
``x_min <= x <= x_max`` (where an interval model, for example the sector bounds of the three tanks,
holds) and the sensor checks its event law every ``sample_period`` seconds (0: continuously). Every
item defaults to zero width, and :meth:`Uncertainty.exact` is today's exactly known, noise-free plant.
This module checks the declaration against the nominal system; the robust observer that uses it
is :mod:`etpo.shared.observer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etpo.shared.errors import ModelError
from etpo.shared.model import PositiveSystem, metzler_violations

__all__ = ["INPUT_REFERENCES", "Uncertainty"]

#: What the held input's band is kept around (``[uncertainty] input_reference``).
INPUT_REFERENCES = ("held", "program")

#: Round-off allowed when the nominal matrix is compared with its declared bounds.
_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """Declared bounds on a real plant (see the module docstring). Arrays are copies, never views.

    Attributes
    ----------
    A_lo, A_hi : (n, n) ndarray
        Elementwise bounds on the true state matrix; both Metzler.
    B_lo, B_hi : (n, m) ndarray
        Elementwise bounds on the true input matrix (non-negative lower bound).
    w_lo, w_hi : (n,) ndarray
        Bounds on the additive disturbance ``w(t)``.
    v_abs, v_rel : (r,) ndarray
        Noise bound ``|v_i| <= v_abs_i + v_rel_i |y_i|`` per output, both >= 0.
    y_min, y_max : (r,) ndarray
        The sensor's range per output; a reading at a limit is saturated (``-inf``/``inf``: no limit).
    x0_lo, x0_hi : (n,) ndarray or None
        The prior box of the initial state; ``None`` when not declared (the scenario's
        ``xlow0``/``xhat0`` are then the start).
    sample_period : float
        Period ``h`` of the sensor's event monitor in seconds; 0 is the exact (continuous) monitor.
    x_min, x_max : (n,) ndarray or None
        The declared operating range of the state (``None``: ``0`` and ``inf``). The interval model
        is claimed only inside it; a finite ``x_max`` bounds the sampled monitor's margin.
    input_band : float or None
        The band of the held input that ``w_lo``/``w_hi`` cover (they include ``-/+ B_hi input_band``):
        the sensor may hold the transmitted input up to this far from the true one
        (:mod:`etpo.shared.input_band` moves it); ``None``: not declared.
    input_reference : {"held", "program"}
        What the input band is kept around: ``"held"`` (default), the last transmitted input;
        ``"program"``, the scenario's input schedule, a program both sides know, until a sample's
        input leaves it (then the held input, as ``"held"``; :mod:`etpo.shared.input_band`).
    """

    A_lo: np.ndarray
    A_hi: np.ndarray
    B_lo: np.ndarray
    B_hi: np.ndarray
    w_lo: np.ndarray
    w_hi: np.ndarray
    v_abs: np.ndarray
    v_rel: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    x0_lo: np.ndarray | None = None
    x0_hi: np.ndarray | None = None
    sample_period: float = 0.0
    x_min: np.ndarray | None = None
    x_max: np.ndarray | None = None
    input_band: float | None = None
    input_reference: str = "held"
    source: str = field(default="", compare=False)

    @classmethod
    def exact(cls, system: PositiveSystem) -> Uncertainty:
        """Zero width everywhere: the exactly known, noise-free plant."""
        n, r = system.n, system.r
        return cls(
            A_lo=system.A.copy(),
            A_hi=system.A.copy(),
            B_lo=system.B.copy(),
            B_hi=system.B.copy(),
            w_lo=np.zeros(n),
            w_hi=np.zeros(n),
            v_abs=np.zeros(r),
            v_rel=np.zeros(r),
            y_min=np.full(r, -np.inf),
            y_max=np.full(r, np.inf),
        )

    @classmethod
    def declare(cls, system: PositiveSystem, table: dict[str, Any], where: str = "uncertainty") -> Uncertainty:
        """Build and check the bounds of an ``[uncertainty]`` table (keys already checked by the schema).

        ``A_rel``/``B_rel`` give a relative half-width ``rel |A|`` around the nominal matrix
        (the off-diagonal lower bound is clipped at 0, so it stays Metzler); explicit
        ``A_lo``/``A_hi`` win over it. Scalars broadcast to every output or state.

        Raises
        ------
        ModelError
            Naming the key and the entry: a shape mismatch, a bound that does not contain the
            nominal model, a non-Metzler ``A`` bound, a negative ``B_lo``, ``w_lo > w_hi``,
            ``y_min >= y_max``, or an empty prior box.
        """
        n, m, r = system.n, system.m, system.r
        base = cls.exact(system)

        def vec(name: str, size: int, default: np.ndarray) -> np.ndarray:
            if table.get(name) is None:
                return default.copy()
            v = np.asarray(table[name], dtype=float)
            v = np.full(size, float(v)) if v.ndim == 0 else v.ravel()
            if v.size != size:
                raise ModelError(f"{where}.{name} must have {size} entries, got {v.size}")
            return v

        def mat(name: str, shape: tuple[int, int], default: np.ndarray) -> np.ndarray:
            if table.get(name) is None:
                return default.copy()
            M = np.asarray(table[name], dtype=float)
            if M.shape != shape:
                raise ModelError(f"{where}.{name} must be {shape[0]} x {shape[1]}, got shape {M.shape}")
            return M

        def around(nominal: np.ndarray, rel: float | None, metzler: bool) -> tuple[np.ndarray, np.ndarray]:
            if not rel:
                return nominal.copy(), nominal.copy()
            half = rel * np.abs(nominal)
            lo, hi = nominal - half, nominal + half
            if metzler:
                off = ~np.eye(nominal.shape[0], dtype=bool)
                lo[off] = np.maximum(lo[off], 0.0)
            else:
                lo = np.maximum(lo, 0.0)
            return lo, hi

        A_lo0, A_hi0 = around(system.A, table.get("A_rel"), metzler=True)
        B_lo0, B_hi0 = around(system.B, table.get("B_rel"), metzler=False)
        A_lo, A_hi = mat("A_lo", (n, n), A_lo0), mat("A_hi", (n, n), A_hi0)
        B_lo, B_hi = mat("B_lo", (n, m), B_lo0), mat("B_hi", (n, m), B_hi0)
        x0_lo = None if table.get("x0_lo") is None else vec("x0_lo", n, np.zeros(n))
        x0_hi = None if table.get("x0_hi") is None else vec("x0_hi", n, np.zeros(n))
        if (x0_lo is None) != (x0_hi is None):
            raise ModelError(f"{where}: give both x0_lo and x0_hi (the prior box), or neither")
        x_min = None if table.get("x_min") is None else vec("x_min", n, np.zeros(n))
        x_max = None if table.get("x_max") is None else vec("x_max", n, np.zeros(n))
        u = cls(
            A_lo=A_lo,
            A_hi=A_hi,
            B_lo=B_lo,
            B_hi=B_hi,
            w_lo=vec("w_lo", n, base.w_lo),
            w_hi=vec("w_hi", n, base.w_hi),
            v_abs=vec("v_abs", r, base.v_abs),
            v_rel=vec("v_rel", r, base.v_rel),
            y_min=vec("y_min", r, base.y_min),
            y_max=vec("y_max", r, base.y_max),
            x0_lo=x0_lo,
            x0_hi=x0_hi,
            sample_period=float(table.get("sample_period") or 0.0),
            x_min=x_min,
            x_max=x_max,
            input_band=None if table.get("input_band") is None else float(table["input_band"]),
            input_reference=str(table.get("input_reference") or "held"),
            source=where,
        )
        u.check(system)
        return u

    def check(self, system: PositiveSystem) -> None:
        """Raise :class:`ModelError` naming the first entry that makes the declaration inconsistent."""
        w = self.source or "uncertainty"
        self._check_finite(w)
        for name, lo, hi, nominal in (
            ("A", self.A_lo, self.A_hi, system.A),
            ("B", self.B_lo, self.B_hi, system.B),
        ):
            for label, bad in (
                (f"{name}_lo > {name}", lo > nominal + _TOL),
                (f"{name}_hi < {name}", hi < nominal - _TOL),
            ):
                if np.any(bad):
                    i, j = (int(k) for k in np.argwhere(bad)[0])
                    raise ModelError(
                        f"{w}: {label} at [{i}, {j}] ({lo[i, j]:g} <= {nominal[i, j]:g} <= {hi[i, j]:g} fails): "
                        f"the bounds must contain the nominal model"
                    )
        for name, M in (("A_lo", self.A_lo), ("A_hi", self.A_hi)):
            bad = metzler_violations(M)
            if bad:
                i, j, low = bad[0]
                raise ModelError(f"{w}.{name} is not Metzler: entry [{i}, {j}] = {low:g} < 0")
        if np.any(self.B_lo < 0):
            i, j = (int(k) for k in np.argwhere(self.B_lo < 0)[0])
            raise ModelError(f"{w}.B_lo[{i}, {j}] = {self.B_lo[i, j]:g} < 0: the input matrix must stay >= 0")
        for name, arr in (("v_abs", self.v_abs), ("v_rel", self.v_rel)):
            if np.any(arr < 0) or not np.all(np.isfinite(arr)):
                raise ModelError(f"{w}.{name} must be finite and >= 0, got {arr.tolist()}")
        if np.any(self.v_rel >= 1):
            i = int(np.flatnonzero(self.v_rel >= 1)[0])
            raise ModelError(
                f"{w}.v_rel[{i}] = {self.v_rel[i]:g} must be < 1: with |v| <= v_rel |y| >= |y| a reading proves "
                "nothing about the output"
            )
        for lo_name, hi_name, lo, hi, strict in (
            ("w_lo", "w_hi", self.w_lo, self.w_hi, False),
            ("y_min", "y_max", self.y_min, self.y_max, True),
            ("x0_lo", "x0_hi", self.x0_lo, self.x0_hi, False),
            ("x_min", "x_max", self.state_min, self.state_max, True),
        ):
            if lo is None or hi is None:
                continue
            bad = lo >= hi if strict else lo > hi
            if np.any(bad):
                i = int(np.flatnonzero(bad)[0])
                raise ModelError(f"{w}.{lo_name}[{i}] = {lo[i]:g} is not below {w}.{hi_name}[{i}] = {hi[i]:g}")
        if self.x0_lo is not None and np.any(self.x0_lo < 0):
            i = int(np.flatnonzero(self.x0_lo < 0)[0])
            raise ModelError(f"{w}.x0_lo[{i}] = {self.x0_lo[i]:g} < 0: a positive system's state is >= 0")
        if self.x_min is not None and np.any(self.x_min < 0):
            i = int(np.flatnonzero(self.x_min < 0)[0])
            raise ModelError(f"{w}.x_min[{i}] = {self.x_min[i]:g} < 0: a positive system's state is >= 0")
        if self.input_band is not None and not (np.isfinite(self.input_band) and self.input_band >= 0):
            raise ModelError(f"{w}.input_band must be a finite number >= 0, got {self.input_band}")
        if self.input_reference not in INPUT_REFERENCES:
            raise ModelError(
                f"{w}.input_reference must be one of {', '.join(INPUT_REFERENCES)}, got {self.input_reference!r}"
            )
        if self.input_reference == "program" and self.input_band is None:
            raise ModelError(f'{w}.input_reference = "program" needs the band kept around it: declare input_band')
        if self.input_band:
            # A w that covers the held input's error up to input_band holds -/+ B 1 input_band at least:
            # narrower, it contradicts its own declaration (and re-declaring it for a smaller band would cross it).
            held = self.B_lo.sum(axis=1) * self.input_band
            thin = self.w_hi - self.w_lo < 2.0 * held - _TOL * (1.0 + np.abs(self.w_hi) + np.abs(self.w_lo))
            if np.any(thin):
                i = int(np.flatnonzero(thin)[0])
                raise ModelError(
                    f"{w}: w_lo[{i}] = {self.w_lo[i]:g} .. w_hi[{i}] = {self.w_hi[i]:g} is narrower than the held "
                    f"input alone moves x{i + 1}' (-/+ {held[i]:g}: B_lo 1 input_band = {self.input_band:g}); "
                    "a w that covers the input band includes it"
                )
        if not (np.isfinite(self.sample_period) and self.sample_period >= 0):
            raise ModelError(f"{w}.sample_period must be a finite number of seconds >= 0, got {self.sample_period}")
        if self.sample_period > 0 and not np.all(np.isfinite(self.state_max)):
            i = int(np.flatnonzero(~np.isfinite(self.state_max))[0])
            raise ModelError(
                f"{w}.sample_period = {self.sample_period:g} s needs a finite x_max (x_max[{i}] is not declared): "
                "the sampled monitor's margin is proven from the state's range"
            )

    def _check_finite(self, w: str) -> None:
        """No NaN anywhere, and +/-inf only where it means "no limit": ``y_min = -inf``, ``y_max = inf``,
        ``x_max = inf``. Model, disturbance, noise bounds, the prior box and ``x_min`` are finite."""
        items: list[tuple[str, np.ndarray | None, float | None]] = [
            ("x_min", self.x_min, None), ("x_max", self.x_max, np.inf), ("x0_lo", self.x0_lo, None),
            ("x0_hi", self.x0_hi, None), ("A_lo", self.A_lo, None), ("A_hi", self.A_hi, None),
            ("B_lo", self.B_lo, None), ("B_hi", self.B_hi, None), ("w_lo", self.w_lo, None),
            ("w_hi", self.w_hi, None), ("v_abs", self.v_abs, None), ("v_rel", self.v_rel, None),
            ("y_min", self.y_min, -np.inf), ("y_max", self.y_max, np.inf),
        ]  # fmt: skip
        for name, arr, no_limit in items:
            if arr is None:
                continue
            bad = ~np.isfinite(arr) & ~(arr == no_limit if no_limit is not None else False)
            if np.any(bad):
                idx = ", ".join(str(int(k)) for k in np.argwhere(bad)[0])
                allowed = "" if no_limit is None else f" or {no_limit:g} (no limit)"
                raise ModelError(
                    f"{w}.{name}[{idx}] = {arr[tuple(np.argwhere(bad)[0])]:g}: must be a finite number{allowed}"
                )

    @property
    def state_min(self) -> np.ndarray:
        """The declared lower end of the state's range (zeros when not declared)."""
        return np.zeros(self.A_lo.shape[0]) if self.x_min is None else self.x_min

    @property
    def state_max(self) -> np.ndarray:
        """The declared upper end of the state's range (``inf`` when not declared)."""
        return np.full(self.A_lo.shape[0], np.inf) if self.x_max is None else self.x_max

    @property
    def is_exact(self) -> bool:
        """Whether every bound has zero width (today's exactly known, noise-free plant)."""
        return not self.needs_robust_observer and self.x0_lo is None

    @property
    def needs_robust_observer(self) -> bool:
        """Whether anything but the prior box and the state range is uncertain (model, disturbance,
        noise, sensor range or a sampled monitor).

        A prior box alone is today's observer started at the box's corners; a state range alone
        changes nothing but what the observer checks.
        """
        return bool(
            not np.array_equal(self.A_lo, self.A_hi)
            or not np.array_equal(self.B_lo, self.B_hi)
            or np.any(self.w_lo)
            or np.any(self.w_hi)
            or np.any(self.v_abs)
            or np.any(self.v_rel)
            or not np.all(np.isinf(self.y_min))
            or not np.all(np.isinf(self.y_max))
            or self.sample_period > 0
        )

    def noise_bound(self, y: np.ndarray) -> np.ndarray:
        """The half-width ``v_abs + v_rel |y|`` of the noise on a reading ``y``."""
        return self.v_abs + self.v_rel * np.abs(y)

    def saturated(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which readings sit at the bottom and at the top of the sensor's range."""
        return y <= self.y_min, y >= self.y_max

    def to_dict(self) -> dict[str, Any]:
        """The explicit bounds (TOML-ready; an unlimited sensor range and an absent prior box left out)."""
        out: dict[str, Any] = {
            "A_lo": self.A_lo.tolist(),
            "A_hi": self.A_hi.tolist(),
            "B_lo": self.B_lo.tolist(),
            "B_hi": self.B_hi.tolist(),
            "w_lo": self.w_lo.tolist(),
            "w_hi": self.w_hi.tolist(),
            "v_abs": self.v_abs.tolist(),
            "v_rel": self.v_rel.tolist(),
        }
        if not np.all(np.isinf(self.y_min)) or not np.all(np.isinf(self.y_max)):
            out["y_min"], out["y_max"] = self.y_min.tolist(), self.y_max.tolist()  # TOML writes inf
        if self.x0_lo is not None and self.x0_hi is not None:
            out["x0_lo"], out["x0_hi"] = self.x0_lo.tolist(), self.x0_hi.tolist()
        if self.sample_period > 0:
            out["sample_period"] = float(self.sample_period)
        for name in ("x_min", "x_max"):
            v = getattr(self, name)
            if v is not None:
                out[name] = v.tolist()  # TOML writes inf
        if self.input_band is not None:
            out["input_band"] = float(self.input_band)
        if self.input_reference != "held":  # the default is not written: every design id made before stays
            out["input_reference"] = self.input_reference
        return out
