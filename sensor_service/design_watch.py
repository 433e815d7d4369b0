"""The sensor's side of a design-id refusal: say so when the observer holds another design.

An observer refuses every sample whose design id differs from its own (counted under ``design``,
logged once) and answers the plant's first refused samples with one estimate of status ``waiting``
on the plant's estimate key, carrying its own design id (rate-limited). The sensor listens on that
key only until the first estimate arrives: one of its own design means the observer takes its
samples, one of another design is logged as one line naming both ids, and the watch ends either way
(so it costs a subscription and an estimate or two, not the stream of estimates).
"""

from __future__ import annotations

import logging
import threading

import zenoh

from etpo.shared.wire import DESIGN, WireError, decode_estimate

__all__ = ["DesignWatch"]

log = logging.getLogger("etpo.sensor")

#: Wall seconds :meth:`DesignWatch.close` waits for the watch thread.
_JOIN = 1.0


class DesignWatch:
    """Watch ``etpo/<plant>/estimate`` for the first estimate, then stop.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        The plant's estimate key.
    design_id : str
        The sensor's design id.
    """

    def __init__(self, session: zenoh.Session, key: str, design_id: str) -> None:
        self.key = key
        self.design_id = design_id
        #: The observer's refusal, one line (``None``: none seen).
        self.refused: str | None = None
        #: An estimate of this design was seen: an observer takes the samples.
        self.matched = False
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
        self._closed = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._watch, name="etpo-design-watch", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        for sample in self._sub:  # blocks with the GIL released; ends when the subscriber is undeclared
            try:
                decode_estimate(sample.payload.to_bytes(), design_id=self.design_id)
            except WireError as exc:
                if exc.reason != DESIGN:
                    continue  # not an estimate at all: not this watch's business
                self.refused = (
                    f"the observer on {self.key} refuses this sensor's samples: {exc.detail} "
                    "(give the sensor and the observer the same design file)"
                )
                log.error("%s", self.refused)
            else:
                self.matched = True
            break
        self._undeclare()

    def _undeclare(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._sub.undeclare()

    def close(self) -> None:
        """Stop watching (before the session closes)."""
        self._undeclare()
        self._thread.join(timeout=_JOIN)

    def summary(self) -> dict[str, object]:
        return {"observer_refused": self.refused, "observer_seen": self.matched or self.refused is not None}
