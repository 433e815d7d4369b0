"""Publishing samples the way the sensor service does, for the latency and throughput drivers.

:func:`declare_sensor_entities` declares, for one plant, exactly what the sensor service declares
(``etpo.sensor_service.service._Channel.declare``: same keys, same QoS: reliable, congestion control
BLOCK, miss detection with the sporadic heartbeat, publisher detection, a sample cache and a status
cache of 1, the plant's and the session's liveliness tokens), so the observer cannot tell the
driver from a sensor. :func:`synthetic_events` makes a long, valid sample stream: outputs of the
design's plant at irregular times (so every propagation step of the observer is a new one, as with
an event law), encoded as the sensor encodes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from etpo.sensor_service.service import new_session_id
from etpo.shared.design_file import Design
from etpo.shared.event_law import TRIGGER_LOWER, TRIGGER_UPPER, Event
from etpo.shared.keys import PlantKeys
from etpo.shared.qos import stream_publisher
from etpo.shared.sensor_core import SampleSource
from etpo.shared.wire import SensorState, SensorStatus, encode_sample, encode_sensor_status

__all__ = [
    "SensorEntities",
    "declare_sensor_entities",
    "encode_events",
    "new_session_id",
    "sensor_like_publisher",
    "status_payload",
    "synthetic_events",
]


@dataclass
class SensorEntities:
    """The publishers and token of one plant; :meth:`undeclare` before closing the session."""

    samples: Any
    status: Any
    tokens: list[Any]

    def leave(self) -> None:
        """Undeclare the tokens (after END), as a sensor leaving does; the publishers keep serving their caches.

        An observer takes an unauthenticated END as the end of the stream only once its sensor has
        left (``--until-end``: a forged END must not end a run whose sensor still sends).
        """
        for token in self.tokens:
            token.undeclare()
        self.tokens.clear()

    def undeclare(self) -> None:
        """Tokens first (an observer must see END before the sensor goes), then the publishers."""
        self.leave()
        self.status.undeclare()
        self.samples.undeclare()


def sensor_like_publisher(session: zenoh.Session, key: str, *, cache: int) -> Any:
    """An AdvancedPublisher on ``key`` with the sensor's sample-publisher settings (:mod:`etpo.shared.qos`)."""
    return stream_publisher(session, key, cache=cache)


def declare_sensor_entities(session: zenoh.Session, plant_id: str, session_id: int, *, cache: int) -> SensorEntities:
    """Declare the sample and status publishers and the liveliness tokens of ``plant_id``."""
    keys = PlantKeys.for_plant(plant_id)
    samples = sensor_like_publisher(session, keys.samples, cache=cache)
    status = stream_publisher(session, keys.status, cache=1)
    liveliness = session.liveliness()
    tokens = [liveliness.declare_token(keys.alive_session(session_id)), liveliness.declare_token(keys.alive)]
    return SensorEntities(samples, status, tokens)


def status_payload(
    design: Design, session_id: int, state: SensorState, last_seq: int, t: float, horizon: float
) -> bytes:
    """A START/END status as the sensor sends it at ``speed = 0`` (certified: the default law's stream)."""
    status = SensorStatus(session_id, state, last_seq, float(t), float(horizon), 0.0, 0.0, True)
    return encode_sensor_status(design.design_id, status)


def synthetic_events(design: Design, count: int, *, seed: int = 0, mean_step: float | None = None) -> list[Event]:
    """``count`` samples ``y(t_k)`` of the design's plant at irregular, increasing times.

    Steps are uniform in ``[0.5, 1.5] mean_step`` (default: horizon / 100). Reasons alternate between
    the band edges; the sequence starts at 0 at ``t = 0``.
    """
    rng = np.random.default_rng(seed)
    step = design.scenario.horizon / 100 if mean_step is None else mean_step
    ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5 * step, 1.5 * step, count - 1))])
    source = SampleSource(design, policy="periodic", period=step, horizon=float(ts[-1]) + step)
    _, X, _ = source.trajectory(step / 8)
    C = design.system.C
    # Outputs at the exact times would cost one matrix exponential each; the march is exact at
    # its grid, so each sample takes the output at the nearest grid point (any valid output will do).
    idx = np.minimum(np.rint(ts / (step / 8)).astype(int), len(X) - 1)
    Y = np.maximum(X[idx] @ C.T, 0.0)
    return [Event(k, float(ts[k]), Y[k], TRIGGER_UPPER if k % 2 else TRIGGER_LOWER, 0) for k in range(count)]


def encode_events(design: Design, session_id: int, events: list[Event]) -> list[bytes]:
    """The sample payloads of ``events`` (as the sensor encodes them)."""
    return [encode_sample(design.design_id, session_id, ev) for ev in events]
