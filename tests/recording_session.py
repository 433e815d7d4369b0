"""The in-process stand-in session of :mod:`etpo.benchmarks.inproc`, with ``Session.put`` too.

The observer puts the estimates of a plant whose sensor's token it has not seen (issue 17: floods)
on the session instead of declaring a publisher for it; this records them under their key, as a
publisher's puts are. (To be folded into ``etpo.benchmarks.inproc.RecordingSession``.)
"""

from __future__ import annotations

from typing import Any

from etpo.benchmarks.inproc import RecordingSession as _Base

__all__ = ["RecordingSession"]


class RecordingSession(_Base):
    def put(self, key: str, payload: bytes, **_: Any) -> None:
        self.sent.setdefault(str(key), []).append(bytes(payload))
