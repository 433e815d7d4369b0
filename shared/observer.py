"""The event-based positive observer and its lower companion: an exact, guaranteed bracket.

Between events the paper's observer (its eq. 6, with the known input added) is

.. math::

    \\dot{\\hat x} = (A - L C)\\, \\hat x + B u + L\\, \\beta y(t_k),

a linear system with constant forcing on ``[t_k, t_{k+1})``, so it is propagated exactly by
:class:`~etpo.shared.propagation.BracketDynamics` (both observers as one system of ``2 n``
states). With ``e = \\hat x - x`` one gets
``\\dot e = (A - L C) e + L (\\beta y(t_k) - y)``: if ``A - L C`` is Metzler, ``L >= 0``,
``e(0) >= 0`` and the law keeps ``y <= \\beta y(t_k)``, then ``e(t) >= 0`` -- ``\\hat x`` is an
**upper** estimate. The same structure driven by the band's lower edge
``\\underline y = y(t_k) / (1 + \\alpha)`` and started below the truth (at 0) is a **lower**
estimate, so ``lower <= x <= upper`` for all ``t`` and the midpoint is the point estimate.
Both are non-negative because ``A - L C`` is Metzler and every forcing term is ``>= 0``.

For a plant with declared bounds (:class:`~etpo.shared.uncertainty.Uncertainty`) the same pair runs
the interval model: the upper half ``A_hi - L C``, ``B_hi``, ``w_hi``, the lower ``A_lo - L C``,
``B_lo``, ``w_lo``, both driven by what the band proves about the true output
(:class:`~etpo.shared.proven_band.ProvenBand`), and each received sample cuts the bracket down to
what it proves (:func:`~etpo.shared.measurement.intersect`); docs/design.md, "Robust bracket", has
the proof. With no uncertainty declared all of this is the exact observer above, bit for bit.

Every law but the paper's (docs/design.md, "Laws") also carries the open-loop interval bracket and meets
the two at every sample and silent check, cuts at the silent checks of an
exact monitor on a grid of the design's own, and a ``predictive`` law's ``model``
predictor runs a point state in the same :class:`~etpo.shared.propagation.BracketDynamics`
(:meth:`BracketObserver.restart_point`); which dynamics a design runs is :mod:`etpo.shared.law_dynamics`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from etpo.shared import laws
from etpo.shared.assumptions import AssumptionMonitor
from etpo.shared.event_law import drive_edges
from etpo.shared.input_band import off_program, program_of
from etpo.shared.law_dynamics import (
    bounds_of,
    check_period,
    cut_period,
    dynamics_for,
    intersects,
    open_loop_dynamics,
    proven_band,
)
from etpo.shared.measurement import intersect, reading_interval
from etpo.shared.plant_file import InputSchedule
from etpo.shared.proven_band import ProvenBand

if TYPE_CHECKING:
    from etpo.shared.design_file import Design

__all__ = ["BRACKET_RTOL", "BracketObserver", "Estimate", "bracket_tolerance"]


#: Relative round-off allowance of a bracket check: the margins ``upper - x`` and ``x - lower`` are
#: differences of numbers of the size of ``x``.
BRACKET_RTOL = 1e-9


def bracket_tolerance(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``BRACKET_RTOL * max(1, max |x|)`` (over ``axis``): how far outside ``[lower, upper]``
    round-off may put a state before a check calls the bracket broken."""
    return BRACKET_RTOL * np.maximum(1.0, np.abs(np.asarray(x, dtype=float)).max(axis=axis))


@dataclass(frozen=True)
class Estimate:
    """The observer's bracket at time ``t``.

    Attributes
    ----------
    t : float
    upper, lower, midpoint : (n,) ndarray
    """

    t: float
    upper: np.ndarray
    lower: np.ndarray
    midpoint: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """As JSON-able data (floats round-trip exactly)."""
        return {"t": float(self.t), **{k: [float(v) for v in getattr(self, k)] for k in ("upper", "lower", "midpoint")}}

    @classmethod
    def from_dict(cls, d: dict[str, Any], n: int) -> Estimate:
        """The estimate of :meth:`to_dict` (``n`` states). Raises ``KeyError``, ``TypeError`` or
        ``ValueError`` on anything else."""
        return cls(float(d["t"]), *(_finite(d[k], n) for k in ("upper", "lower", "midpoint")))


class BracketObserver:
    """Upper and lower event-based positive observers, propagated exactly.

    Parameters
    ----------
    design : Design
        Plant, gain ``L`` and event law (whose band edges drive the two observers).
    xhat0, xlow0 : (n,) array_like, optional
        Initial upper and lower estimates (default: the design's scenario).
    t0 : float
        Plant time of the initial estimates.

    Notes
    -----
    The state is one representation: the time :attr:`t`, the bracket ``z = [upper; lower]``
    (``2 n`` floats) in the coordinates of the design's :class:`BracketDynamics
    <etpo.shared.propagation.BracketDynamics>` (modal, when it has a modal form), the held sample
    and the forcing it sets. Before the first sample arrives the
    held outputs are zero, so the estimates follow the plant's free response (plus the known
    input). ``apply`` must be called with non-decreasing times; the services check that before
    calling. The dynamics (:func:`dynamics_for`) are shared by every observer of the same design.

    An uncertain design (:func:`intersects`) intersects the bracket with every sample and records
    what it sees in :attr:`assumptions` (an :class:`~etpo.shared.assumptions.AssumptionMonitor`);
    its samples are applied one by one (:attr:`bulk_ok` is false).
    """

    def __init__(
        self, design: Design, *, xhat0: np.ndarray | None = None, xlow0: np.ndarray | None = None, t0: float = 0.0
    ) -> None:
        sysm = design.system
        self.design = design
        self.law = design.law
        self.inputs = design.scenario.input
        self.dynamics = dynamics_for(design)
        n = sysm.n
        z0 = np.concatenate(
            [
                np.asarray(design.scenario.xhat0 if xhat0 is None else xhat0, dtype=float).reshape(n),
                np.asarray(design.scenario.xlow0 if xlow0 is None else xlow0, dtype=float).reshape(n),
            ]
        )
        self.t = float(t0)
        self._constant_input = len(self.inputs.times) == 1
        self._eu0 = self.dynamics.input_forcing(self.inputs.at(0.0))
        # The state, in the dynamics' coordinates (lists of floats): the bracket q (and a predictive
        # law's point state after it, started at the midpoint), the held sample y and the part of
        # the forcing it holds, c = K d (plus E u under a constant known input, which makes c the
        # whole held forcing; a switching input is added at each time instead).
        p = self.dynamics.p
        self._q = self.dynamics.coords(np.concatenate([z0, 0.5 * (z0[:n] + z0[n:])]) if p else z0)
        # The open-loop interval bracket carried alongside (laws.encloses), in its own dynamics' coordinates.
        self._open = open_loop_dynamics(design) if laws.encloses(self.law) else None
        self._qo: list[Any] = [] if self._open is None else self._open.coords(z0)
        self._eo = [] if self._open is None else self._open.input_forcing(self.inputs.at(0.0))
        self._C_pinv = np.linalg.pinv(sysm.C) if p else None
        # The model predictor's projection onto the unmeasured directions, and the last sample's time.
        self._P_unseen = np.eye(n) - self._C_pinv @ sysm.C if self._C_pinv is not None else None
        self._t_sample = float(t0)
        self._y: list[float] = [0.0] * sysm.r
        self._c: list[Any] = self._holding([0.0] * (2 * n + p))  # no drive before the first sample
        self.samples_applied = 0
        self._input_held = False
        # The input program the sensor keeps its input band around (None: the held input; ended by a
        # sample off it, as on the sensor: etpo.shared.input_band).
        self._program = program_of(design)
        self._input_band = 0.0 if design.uncertainty is None else float(design.uncertainty.input_band or 0.0)
        bounds = bounds_of(design)
        self._bounds = bounds
        self._predictive = laws.predictive(self.law)
        self._offset = np.zeros(sysm.r)
        self._robust = intersects(design)
        #: The declared state box ``(x_min, x_max)`` the bracket is met with (docs/design.md, "Laws"), if declared.
        unc = design.uncertainty
        declared = unc is not None and (unc.x_min is not None or unc.x_max is not None) and self._robust
        self._box = (unc.state_min, unc.state_max) if declared else None
        #: What this observer has seen of the declared assumptions (checks nothing for an exact plant).
        self.assumptions = AssumptionMonitor(bounds if self._robust else None)
        if self._robust:
            self._band: ProvenBand | None = proven_band(design)
            self.assumptions.check_bracket(self.t, self.lower, self.upper)
        else:
            self._band = None
        #: The period of the cuts (:func:`cut_period`): a check that sent nothing proves the output in the
        #: band at ``t = j * check_period`` (the sensor's checks, or under the exact monitor a grid of the
        #: design's own), and a predictive law checked every ``sample_period`` re-holds its drive there (0: none).
        self.check_period = cut_period(design)
        #: Plant time up to which the sensor attested its checks (the observer service sets it): a silent
        #: check time after it proves nothing, so no cut is taken there (``inf``: every check counts).
        self.checked_until = math.inf
        # The state at the latest check time reached since the last sample: (t, q, c, qo, first empty cut).
        self._cut_memo: tuple[float, list[Any], list[Any], list[Any], float | None] | None = None
        # A predictive law checked every sample_period re-holds its drive at each check (snapshots keep it).
        #: The sensor's own check period (0: the exact monitor), the margin an attestation extends to.
        self.sensor_check_period = check_period(design)
        self._holds_checks = self._predictive and self.sensor_check_period > 0
        # Under the exact monitor every instant is a silent check: between the grid's cuts the published
        # bracket is cut to the band too (not for min_inter_event > 0, whose band is not kept in the dead time).
        self._publish_cuts = self.check_period > 0 and not self._holds_checks and self.sensor_check_period == 0

    @property
    def n(self) -> int:
        return self.dynamics.n

    @property
    def constant_input(self) -> bool:
        """The known input never switches and samples may be taken in bulk (:attr:`bulk_ok`): the held
        forcing is the scenario's, constant between samples, as the batch engine assumes."""
        return self._constant_input and self.bulk_ok

    @property
    def bulk_ok(self) -> bool:
        """Samples may be applied in bulk (:meth:`take`): an exact design under the scenario's input.
        False for a design that intersects at each sample, or once a sample carried its own input."""
        return not self._robust and not self._input_held

    @property
    def z(self) -> list[float]:
        """The bracket ``[upper; lower]`` at :attr:`t`, ``2 n`` floats (met with the open-loop one, if carried)."""
        return self._met(self._q, self._qo)[0]

    def _met(self, q: list[Any], qo: list[Any], *, box: bool = True) -> tuple[list[float], bool]:
        """``([upper; lower], crossed)``: the driven bracket of ``q``, met with the open-loop one of ``qo``
        (if carried) and (``box``) with the declared state box ``[x_min, x_max]`` (if declared): ``min`` of
        the upper, ``max`` of the lower edges, all valid enclosures while the declared assumptions hold.
        Where they do not overlap (an assumption failed; ``crossed``) the driven bracket's entries are kept."""
        z = self.dynamics.bracket(q)
        n = self.n
        boxed = box and self._box is not None
        if self._open is None and not boxed:
            return z[: 2 * n], False
        up, lo = np.array(z[:n]), np.array(z[n : 2 * n])
        if self._open is not None:
            zo = self._open.bracket(qo)
            up, lo = np.minimum(up, zo[:n]), np.maximum(lo, zo[n:])
        if boxed:
            up, lo = np.minimum(up, self._box[1]), np.maximum(lo, self._box[0])
        crossed = lo > up
        if crossed.any():
            up, lo = np.where(crossed, z[:n], up), np.where(crossed, z[n : 2 * n], lo)
        return [*up.tolist(), *lo.tolist()], bool(crossed.any())

    def _restarted(self, q: list[Any], upper: np.ndarray, lower: np.ndarray) -> tuple[list[Any], list[Any]]:
        """``(q, qo)`` with both brackets restarted at ``[upper; lower]`` (the point state kept)."""
        z = np.concatenate([upper, lower])
        rest = self.dynamics.bracket(q)[2 * self.n :] if self.dynamics.p else []
        q = self.dynamics.coords(np.concatenate([z, rest]) if self.dynamics.p else z)
        return q, ([] if self._open is None else self._open.coords(z))

    def _meet(self, q: list[Any], qo: list[Any], *, box: bool = True) -> tuple[list[Any], list[Any]]:
        """Both brackets restarted at their meet (:meth:`_met`); unchanged without an open-loop one or a box."""
        if self._open is None and (not box or self._box is None):
            return q, qo
        z, _ = self._met(q, qo, box=box)
        n = self.n
        return self._restarted(q, np.array(z[:n]), np.array(z[n:]))

    @property
    def upper(self) -> np.ndarray:
        """Upper estimate at :attr:`t`."""
        return np.array(self.z[: self.n])

    @property
    def lower(self) -> np.ndarray:
        """Lower estimate at :attr:`t`."""
        return np.array(self.z[self.n :])

    @property
    def state(self) -> tuple[list[Any], list[Any]]:
        """``(q, c)``: the bracket and the held forcing at :attr:`t` in the dynamics' coordinates
        (what the batch engine propagates; lists, not to be changed)."""
        return self._q, (self._c if self._constant_input else self.forcing(self.t))

    @property
    def y_held(self) -> np.ndarray:
        """The sample ``y(t_k)`` held since the last one applied (zeros before the first; a copy)."""
        return np.array(self._y)

    @property
    def finite(self) -> bool:
        """Both bounds are finite (a bound that overflowed is no bound)."""
        return all(map(math.isfinite, self.z))

    def forcing(self, t: float) -> list[Any]:
        """The held forcing ``E u(t) + K d`` in the dynamics' coordinates."""
        return self._forcing_with(self._c, t)

    def _forcing_with(self, c: list[Any], t: float) -> list[Any]:
        if self._constant_input:
            return c
        return [a + b for a, b in zip(self.dynamics.input_forcing(self.inputs.at(t)), c, strict=True)]

    def _propagated_with_drive(
        self, t: float, *, record: bool = False, at_t: bool = True
    ) -> tuple[list[Any], list[Any], list[Any]]:
        """``(q, c, qo)`` at ``t``: the state, the held forcing then (it changes between samples only
        under a predictive law checked every ``sample_period``, at each check) and the open-loop bracket."""
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        if t == self.t:
            return self._q, self._c, self._qo
        if self.check_period > 0 and self.samples_applied > 0:
            return self._checked_flow(t, record, at_t)
        return self._flow(self._q, self._c, self.t, t), self._c, self._flow_open(self._qo, self.t, t)

    def _propagated(self, t: float, *, record: bool = False, at_t: bool = True) -> tuple[list[Any], list[Any]]:
        q, _, qo = self._propagated_with_drive(t, record=record, at_t=at_t)
        return q, qo

    def _flow_open(self, qo: list[Any], a: float, b: float) -> list[Any]:
        """The open-loop bracket ``qo`` at ``a`` carried to ``b >= a`` (no drive; the known input)."""
        dyn = self._open
        if dyn is None or b == a:
            return qo
        if self._constant_input:
            return dyn.step(qo, self._eo, b - a)
        cuts = [a, *self.inputs.switch_times(a, b), b]
        for s0, s1 in itertools.pairwise(cuts):
            qo = dyn.step(qo, dyn.input_forcing(self.inputs.at(s0)), s1 - s0)
        return qo

    def _flow(self, q: list[Any], c: list[Any], a: float, b: float) -> list[Any]:
        """The state ``q`` at ``a`` carried to ``b >= a`` under the held part ``c`` (and the known input; no cuts)."""
        if b == a:
            return q
        if self._constant_input:
            return self.dynamics.step(q, c, b - a)
        cuts = [a, *self.inputs.switch_times(a, b), b]
        for s0, s1 in itertools.pairwise(cuts):
            q = self.dynamics.step(q, self._forcing_with(c, s0), s1 - s0)
        return q

    def _predicted(self, q: list[Any]) -> np.ndarray:
        """``yhat = C zeta + e_k`` of the state ``q`` (``zeta``: the point state of the ``model`` predictor,
        or the driven bracket's midpoint, unclipped, as the coupling has it)."""
        z = self.dynamics.bracket(q)
        n = self.n
        point = np.array(z[2 * n :]) if self.dynamics.p else 0.5 * (np.array(z[:n]) + np.array(z[n : 2 * n]))
        return self.design.system.C @ point + self._offset

    def _checked_flow(self, t: float, record: bool, at_t: bool) -> tuple[list[Any], list[Any], list[Any]]:
        """``(q, c, qo)`` at ``t``, with every check time after the last sample, up to ``t`` (``at_t``) or before it.

        The sensor checks its reading every :attr:`check_period` seconds (``t_j = j h``) and sends it
        when it leaves the band; a check before ``t`` that sent nothing proves ``C x(t_j)`` in the
        band widened by the noise bound (:meth:`ProvenBand.checked`), and cutting a valid bracket
        down to it keeps it valid (cooperative comparison). The band is the last sample's (static
        laws) or the one at the prediction ``yhat(t_j)`` of the uncut bracket (predictive: what the
        sensor's replica checks, :meth:`prediction`), whose proven edges the predictive observer
        then holds as its drive to the next check; ``periodic`` keeps no band, so nothing is cut.
        :meth:`apply` leaves out the check at its own ``t_k`` (that check sent the sample);
        :meth:`estimate` and :meth:`advance` use a check at ``t`` (no sample was applied there). The
        states are memoised until the next sample (bit for bit the same operations either way). An
        open-loop bracket carried alongside is met with the driven one at each check, after the
        prediction is taken (the replica's band at ``t_j`` is the prediction of the state before it)."""
        h, band = self.check_period, self._band
        assert band is not None
        tol = 1e-9 * max(1.0, abs(t))
        a, q, c, qo, empty_at = self.t, self._q, self._c, self._qo, None
        memo = self._cut_memo
        if memo is not None and (memo[0] <= t + tol if at_t else memo[0] < t - tol):
            a, q, c, qo, empty_at = memo
        cuts = laws.has_band(self.law)
        if cuts and not self._predictive:
            lo, hi = self._silent_bounds(self._y)
        C = self.design.system.C
        j = math.floor(a / h + 1e-9) + 1
        end = t + tol if at_t else t - tol
        end = min(end, self.checked_until + tol)  # no cut at a check nobody attested
        while j * h < end:
            tj = min(j * h, t)  # a check within round-off of t is taken at t
            j += 1
            if tj <= a:
                continue
            q, qo = self._flow(q, c, a, tj), self._flow_open(qo, a, tj)
            if self._predictive:
                yhat = self._predicted(q)
                lo, hi = self._silent_bounds(yhat)
                if self._holds_checks:
                    c = self._holding(self.dynamics.drive_forcing_floats(band.edges(yhat)))
            q, qo = self._meet(q, qo)
            if cuts:
                z = self.dynamics.bracket(q)
                n = self.n
                cut = intersect(np.array(z[n : 2 * n]), np.array(z[:n]), C, lo, hi)
                if cut.empty:
                    empty_at = tj if empty_at is None else empty_at
                else:
                    q, qo = self._restarted(q, cut.upper, cut.lower)
            a = tj
            self._cut_memo = (a, q, c, qo, empty_at)
        if record and empty_at is not None:
            self.assumptions.check_intersection(empty_at, True)
        return self._flow(q, c, a, t), c, self._flow_open(qo, a, t)

    def advance(self, t: float, *, check_at_t: bool = True) -> None:
        """Move the observer's state to plant time ``t`` (``check_at_t``: also take a check at ``t``,
        which sent nothing; :meth:`apply` moves to its sample's time without it)."""
        if t != self.t:
            self._q, self._c, self._qo = self._propagated_with_drive(t, record=True, at_t=check_at_t)
        self.t = float(t)  # also for an equal t: -0.0 after 0.0 is published as given
        self._cut_memo = None

    def hold(self, y_k: np.ndarray) -> None:
        """Hold the sample ``y(t_k)`` from :attr:`t` on (the outputs that drive both observers).

        Under a ``predictive`` law it also sets the prediction's offset ``e_k = y_k - C zeta(t_k)``, so that
        :meth:`prediction` starts at the sample: ``zeta`` is the bracket's midpoint now (``midpoint``), or
        (``model``) the point state, restarted first at :meth:`restart_point`."""
        self._cut_memo = None
        self._y = np.asarray(y_k, dtype=float).ravel().tolist()
        if self._predictive:
            if self.dynamics.p:
                up, lo = self.upper, self.lower
                before = np.array(self.dynamics.bracket(self._q)[2 * self.n :])
                z = np.concatenate([up, lo, self.restart_point(np.array(self._y), before, up, lo)])
                self._q = self.dynamics.coords(z)
                self._t_sample = self.t
            self._offset = np.zeros(len(self._y))
            self._offset = np.array(self._y) - self._predicted(self._q)
        self._c = self.held_forcing(self._y)

    def restart_point(self, y_k: np.ndarray, before: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
        """The ``model`` predictor's point at a sample (a deterministic function of what both sides hold).

        From its value just before, ``before`` (the bracket's midpoint at the first sample): the unmeasured
        directions are corrected by the least-norm change at the previous sample that would have predicted
        this one (:meth:`unseen_correction`), the result is moved onto ``{C x = y_k}`` by the least-norm
        correction and clipped into the bracket. Clipping may leave ``C zeta != y_k``; the held offset
        ``e_k`` takes the rest."""
        assert self._C_pinv is not None
        C = self.design.system.C
        if self.samples_applied == 0:
            m = 0.5 * (upper + lower)
        else:
            m = before + self.unseen_correction(y_k - C @ before, self.t - self._t_sample)
        z = m + self._C_pinv @ (y_k - C @ m)
        return np.minimum(np.maximum(z, lower), upper)

    def unseen_correction(self, innovation: np.ndarray, dt: float) -> np.ndarray:
        """``Phi P (C Phi P)^+ nu``: the change of the point now that a change ``P d`` in the unmeasured
        directions (``P = I - C^+ C``) at the previous sample, ``dt`` ago, makes to explain the innovation
        ``nu`` in the least-norm sense (``Phi = e^{A dt}``, the point state's own block of the one
        propagator). Zero for ``dt = 0``."""
        assert self._P_unseen is not None
        if dt <= 0:
            return np.zeros(self.n)
        n = self.n
        Phi = self.dynamics.flow.matrices(dt)[0][2 * n :, 2 * n :]
        G = Phi @ self._P_unseen
        C = self.design.system.C
        # (C G)^+ as numpy's pinv computes it, but a singular value below 1e-9 |C| |G| counts as 0: an unmeasured
        # direction the output barely sees over dt (a subnormal entry of the model makes one) explains nothing,
        # where pinv's cut relative to C G's own largest value would divide by it (inf, then NaN bands).
        u, sv, vt = np.linalg.svd(C @ G, full_matrices=False)
        keep = sv > 1e-9 * np.linalg.norm(C) * np.linalg.norm(G)
        inv = vt.T @ (np.divide(1.0, sv, out=np.zeros_like(sv), where=keep)[:, None] * u.T)
        return G @ (inv @ innovation)

    def prediction(self, t: float | None = None) -> np.ndarray:
        """The predictive law's ``yhat(t) = C zeta(t) + e_k`` (``zeta``: the point state, or the midpoint of
        the driven bracket; default ``t``: now), the band's
        centre; the sensor's replica (:mod:`etpo.shared.predictive`) calls the same code on the same data.
        A check at ``t`` is not taken first: its band is this prediction's."""
        return self._predicted(self._propagated(self.t if t is None else t, at_t=False)[0])

    def held_forcing(self, y_k: list[float]) -> list[Any]:
        """What holding ``y_k`` (plain floats) holds of the forcing, in the dynamics' coordinates:
        the drive ``K d`` (``d``: the band edges, :func:`~etpo.shared.event_law.drive_edges`),
        plus ``E u`` under a constant known input (then the whole held forcing). A predictive law
        holds the proven band's offsets at the current prediction offset (its slopes act through
        the coupling of :func:`dynamics_for`), or, checked every ``sample_period``, the proven band
        at ``yhat = C m + e_k = y_k`` until the next check."""
        if self._band is None:
            edges = drive_edges(self.law, y_k)
        elif self._holds_checks:
            edges = self._band.edges(self._predicted(self._q))
        elif self._predictive:
            edges = self._band.affine_edges(self._offset)
        else:
            edges = self._band.edges(y_k)
        return self._holding(self.dynamics.drive_forcing_floats(edges))

    def _holding(self, kd: list[Any]) -> list[Any]:
        return [a + b for a, b in zip(self._eu0, kd, strict=True)] if self._constant_input else kd

    def apply(self, t_k: float, y_k: np.ndarray, u_k: np.ndarray | None = None) -> None:
        """Propagate to ``t_k`` and hold the new sample ``y(t_k)`` from then on.

        ``u_k``, a transmitted input, replaces the scenario's input from ``t_k`` on, held until a
        later sample brings another. An uncertain design then intersects the bracket with what
        ``y_k`` proves (an empty intersection is recorded in :attr:`assumptions` and leaves the
        bracket as it was) and checks the declared ranges.

        Raises
        ------
        ValueError
            If ``u_k`` is not ``m`` finite numbers ``>= 0``.
        """
        self.advance(t_k, check_at_t=False)
        if u_k is not None:
            u = self._checked_input(u_k)
            if self._program is None or off_program(self._program, self._input_band, t_k, u):
                self._hold_input(u)
        if self._robust:
            self._intersect(y_k)
        self.hold(y_k)
        self.samples_applied += 1

    def _checked_input(self, u_k: np.ndarray) -> np.ndarray:
        m = self.inputs.m
        u = np.asarray(u_k, dtype=float).ravel()
        if u.shape != (m,) or not np.all(np.isfinite(u)) or np.any(u < 0):
            raise ValueError(f"a transmitted input must be {m} finite numbers >= 0, got {np.asarray(u_k).tolist()}")
        return u

    @property
    def on_program(self) -> bool:
        """The input band is still kept around the design's input program (``input_reference = "program"``)."""
        return self._program is not None

    def _hold_input(self, u: np.ndarray) -> None:
        """Hold the checked input ``u`` from :attr:`t` on (a program, if any, ends)."""
        m = self.inputs.m
        self._program = None
        if self._band is not None and self._band.margin.any():
            for i in np.flatnonzero(u > self._band.u_max):  # the sampled margin was proven for u <= u_max
                self.assumptions.record(
                    f"input bound u_max[{i}]",
                    self.t,
                    detail=f"transmitted input {u[i]:.6g} > {self._band.u_max[i]:.6g}, the largest the margin covers",
                )
        self.inputs = InputSchedule.constant(u, m)
        self._constant_input = True
        self._input_held = True
        self._eu0 = self.dynamics.input_forcing(u)  # the next hold() folds it into the held forcing
        if self._open is not None:
            self._eo = self._open.input_forcing(u)

    def _intersect(self, y_k: np.ndarray) -> None:
        """Cut the bracket at :attr:`t` down to what the reading ``y_k`` proves; check the ranges."""
        b, band = self._bounds, self._band
        assert band is not None
        y = np.asarray(y_k, dtype=float).ravel()
        mon, t = self.assumptions, self.t
        mon.check_reading(t, y)
        if laws.has_band(self.law) and not self._predictive:  # a predictive band follows yhat, not y_k
            mon.check_band(t, *band.unproven_edges(y))
        lo, hi = reading_interval(y, b.v_abs, b.v_rel, b.y_min, b.y_max)
        if self.design.uncertainty is None:  # an exact plant here for its law: allow the bracket's round-off
            slack = BRACKET_RTOL * np.maximum(1.0, np.abs(y))
            lo, hi = np.maximum(lo - slack, 0.0), hi + slack
        self._q, self._qo = self._meet(self._q, self._qo, box=False)
        z, _ = self._met(self._q, self._qo, box=False)
        n = self.n
        cut = intersect(np.array(z[n:]), np.array(z[:n]), self.design.system.C, lo, hi)
        mon.check_intersection(t, cut.empty)
        if not cut.empty:
            self._q, self._qo = self._restarted(self._q, cut.upper, cut.lower)
        mon.check_bracket(t, cut.lower, cut.upper)  # before the box: an edge beyond it is unverified there
        self._q, self._qo = self._meet(self._q, self._qo)

    def take(self, t: float, q: list[Any], y_k: list[float], c: list[Any], count: int) -> None:
        """Take the result of ``count`` samples applied in bulk with this observer's own
        :attr:`dynamics` (constant input only): the state ``q`` at the last sample's time ``t``
        (dynamics' coordinates), that sample ``y_k`` (plain floats) and the forcing ``c`` it
        holds (:meth:`held_forcing`). The caller passes finite brackets only."""
        if t < self.t:
            raise ValueError(f"observer time cannot go backwards: {t} < {self.t}")
        if not self._constant_input or not self.bulk_ok:
            raise ValueError("samples are applied in bulk only for an exact design under a constant known input")
        self.t = float(t)
        self._q, self._y, self._c = q, y_k, c
        self.samples_applied += int(count)

    def snapshot(self) -> dict[str, Any]:
        """The state as JSON-able data (:meth:`restored` continues from it bit for bit): the
        bracket in plain coordinates for reading, and in the dynamics' own as ``[re, im]`` pairs."""
        z = self.z
        return {
            "t": self.t,
            "upper": z[: self.n],
            "lower": z[self.n :],
            "q": [[complex(v).real, complex(v).imag] for v in self._q],
            **({"qo": [[complex(v).real, complex(v).imag] for v in self._qo]} if self._open is not None else {}),
            "y_held": list(self._y),
            "samples_applied": self.samples_applied,
            **({"u_held": self.inputs.values[0].tolist()} if self._input_held else {}),
            **({"offset": self._offset.tolist()} if self._predictive else {}),
            **({"t_sample": self._t_sample} if self.dynamics.p else {}),
            **({"c": [[complex(v).real, complex(v).imag] for v in self._c]} if self._holds_checks else {}),
            # What the robust observer has seen fail (absent when nothing has: exact designs' snapshots
            # are unchanged).
            **({"assumptions": [asdict(f) for f in self.assumptions.failures]} if self.assumptions.failures else {}),
        }

    @classmethod
    def restored(cls, design: Design, data: dict[str, Any]) -> BracketObserver:
        """The observer of :meth:`snapshot` (a snapshot without ``q`` restarts from its bounds).

        Raises
        ------
        KeyError, TypeError, ValueError
            If ``data`` is not such a snapshot for ``design``.
        """
        n, r = design.system.n, design.system.r
        obs = cls(design, xhat0=_finite(data["upper"], n), xlow0=_finite(data["lower"], n), t0=float(data["t"]))
        if "u_held" in data:  # a transmitted input held (older snapshots: the scenario's, as they were)
            obs._hold_input(obs._checked_input(np.asarray(data["u_held"], dtype=float)))
        if int(data["samples_applied"]) > 0:
            if obs._predictive:  # the offset belongs to the last sample's time, not the snapshot's
                obs._offset = np.array(data["offset"], dtype=float).reshape(r)
                if obs.dynamics.p:
                    obs._t_sample = float(data["t_sample"])
                obs._y = _finite(data["y_held"], r).tolist()
                obs._c = obs.held_forcing(obs._y)
                if obs._holds_checks:  # the drive held since the last check, not the one at the snapshot's time
                    c = np.array(data["c"], dtype=float)
                    cplx = any(isinstance(v, complex) for v in obs._c)
                    obs._c = [complex(a, b) for a, b in c.tolist()] if cplx else c[:, 0].tolist()
            else:
                obs.hold(_finite(data["y_held"], r))
            obs.samples_applied = int(data["samples_applied"])
        for f in data.get("assumptions", ()):
            obs.assumptions.record(str(f["name"]), float(f["t"]), proven=bool(f["proven"]), detail=str(f["detail"]))
        if "q" in data:
            obs._q = _pairs(data["q"], obs._q)
        if obs._open is not None and "qo" in data:
            obs._qo = _pairs(data["qo"], obs._qo)
        return obs

    def estimate(self, t: float | None = None) -> Estimate:
        """The bracket at ``t >= self.t`` (default: now), without changing the state."""
        t = self.t if t is None else float(t)
        q, qo = self._propagated(t)
        n = self.n
        if self.beyond_attestation(t):
            # Past the last attestation the driven bracket rests on a silence nobody checked; the
            # open-loop bracket (met with the driven one only at attested times) needs no silence.
            zo = np.array(self._open.bracket(qo))  # type: ignore[union-attr]
            up, lo = zo[:n], zo[n:]
            if self._box is not None:
                up, lo = np.minimum(up, self._box[1]), np.maximum(lo, self._box[0])
            if self._band is not None:
                lo = np.maximum(lo, 0.0)
            return Estimate(t, up, lo, 0.5 * (up + lo))
        z, _ = self._met(q, qo)
        up, lo = np.array(z[:n]), np.array(z[n:])
        if self._band is not None:  # a disturbance bound below 0 may pull the lower half under x >= 0
            lo = np.maximum(lo, 0.0)
        if self._publish_cuts and self.samples_applied and t <= self.checked_until:  # an attested instant
            up, lo = self._silence_cut(q, up, lo)
        return Estimate(t, up, lo, 0.5 * (up + lo))

    @property
    def guaranteed_without_attestation(self) -> bool:
        """Estimates past the last attestation are still guaranteed: the open-loop bracket is carried
        (:meth:`estimate` publishes it there), so only its width, not its validity, rests on silence."""
        return self._open is not None

    def beyond_attestation(self, t: float) -> bool:
        """``t`` is past the last attested check and the open-loop bracket stands in for the driven one."""
        return self._open is not None and self.samples_applied > 0 and t > self.checked_until

    def _silence_cut(self, q: list[Any], up: np.ndarray, lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The published bracket cut to what the silence since the last sample proves now: under the exact
        monitor the reading has been in the band at every instant, so ``C x(t)`` lies in the band at ``t``
        widened by the noise bound (:meth:`ProvenBand.checked`; the band of ``y_k``, or of the prediction
        ``yhat(t)`` of the state ``q``). Published only: the state is not cut, so the observer's (and a
        predictive sensor's replica's) dynamics do not depend on when estimates are asked for."""
        ylo, yhi = self._silent_bounds(self._predicted(q) if self._predictive else self._y)
        cut = intersect(lo, up, self.design.system.C, ylo, yhi)
        return (up, lo) if cut.empty else (cut.upper, cut.lower)

    def _silent_bounds(self, ref: Any) -> tuple[np.ndarray, np.ndarray]:
        """What a check that sent nothing proves about ``C x`` for the band's reference ``ref``
        (:meth:`ProvenBand.checked`), with the round-off of a band crossing allowed on an exact plant."""
        band = self._band
        assert band is not None
        ylo, yhi = band.checked(ref)
        if self.design.uncertainty is None:
            slack = BRACKET_RTOL * np.maximum(1.0, np.maximum(np.abs(ylo), np.where(np.isfinite(yhi), yhi, 0.0)))
            ylo, yhi = np.maximum(ylo - slack, 0.0), yhi + slack
        return ylo, yhi

    def estimates_on_grid(self, t_end: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ts, U, Lo)`` at ``self.t, self.t + h, ... <= t_end`` for dense traces, without mutating.

        Uses one cached ``(Phi(h), Gamma(h))`` per step (exact within an input piece).
        """
        n = self.n
        if t_end < self.t:
            return np.empty(0), np.empty((0, n)), np.empty((0, n))
        k = int(np.floor((t_end - self.t) / h + 1e-9))
        ts = self.t + h * np.arange(k + 1)
        checks = (self.check_period > 0 or self._publish_cuts or self.beyond_attestation(t_end)) and (
            self.samples_applied > 0
        )
        if self.inputs.switch_times(self.t, t_end) or checks:
            ests = [self.estimate(float(t)) for t in ts]
            return ts, np.array([e.upper for e in ests]), np.array([e.lower for e in ests])
        g = np.array(self.dynamics.bracket(self.forcing(self.t)))  # the forcing in plain coordinates
        Z = self.dynamics.flow.march(np.array(self.dynamics.bracket(self._q)), h, k, g)
        U, Lo = Z[:, :n], Z[:, n : 2 * n]
        if self._open is not None:
            go = np.array(
                self._open.bracket(
                    self._eo if self._constant_input else self._open.input_forcing(self.inputs.at(self.t))
                )
            )
            Zo = self._open.flow.march(np.array(self._open.bracket(self._qo)), h, k, go)
            up, lo = np.minimum(U, Zo[:, :n]), np.maximum(Lo, Zo[:, n:])
            crossed = lo > up
            U, Lo = np.where(crossed, U, up), np.where(crossed, Lo, lo)
        if self._box is not None:
            up, lo = np.minimum(U, self._box[1]), np.maximum(Lo, self._box[0])
            crossed = lo > up
            U, Lo = np.where(crossed, U, up), np.where(crossed, Lo, lo)
        if self._band is not None:
            Lo = np.maximum(Lo, 0.0)
        return ts, U, Lo


def _pairs(data: Any, like: list[Any]) -> list[Any]:
    """A state of ``[re, im]`` pairs (snapshot), in the coordinates (real or complex) of ``like``."""
    pairs = np.array(data, dtype=float)
    if pairs.shape != (len(like), 2) or not np.isfinite(pairs).all():
        raise ValueError(f"expected {len(like)} [re, im] pairs, got {data!r}")
    cplx = any(isinstance(v, complex) for v in like)
    return [complex(a, b) for a, b in pairs.tolist()] if cplx else pairs[:, 0].tolist()


def _finite(v: Any, n: int) -> np.ndarray:
    a = np.array(v, dtype=float)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"expected {n} finite numbers, got {v!r}")
    return a
