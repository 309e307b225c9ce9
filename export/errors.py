"""ExportError: what every export stage raises when it cannot produce a correct graph."""

from __future__ import annotations


class ExportError(RuntimeError):
    """The export could not produce a correct graph (nothing was written); the message says why."""
