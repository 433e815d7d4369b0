"""New lines of a growing log file: how ``etpo demo`` sees its children's output as they write it.

The children write to log files (:class:`etpo.processes.Child`); reading what was appended since
the last call costs one ``read`` and never blocks the demo's loop. A line is returned only once
it is complete (ends in a newline), or at :meth:`LogTail.flush` when the writer has exited.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["LogTail"]


class LogTail:
    """Reads ``path`` incrementally from the start.

    Parameters
    ----------
    path : Path
        The log file (it may not exist yet).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""

    def new_lines(self) -> list[str]:
        """Complete lines appended since the previous call (decoded, newline stripped)."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return []
        self._offset += len(data)
        *lines, self._partial = (self._partial + data).split(b"\n")
        return [ln.decode(errors="replace").rstrip("\r") for ln in lines]

    def flush(self) -> list[str]:
        """Every line left, the last one even without its newline (call after the writer exited)."""
        lines = self.new_lines()
        if self._partial:
            lines.append(self._partial.decode(errors="replace"))
            self._partial = b""
        return lines
