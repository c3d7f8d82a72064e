"""The inspector's one error type: an input it cannot use, named with the reason."""

from __future__ import annotations

from asmcd.errors import AsmcdError


class InspectError(AsmcdError):
    """An input cannot be inspected as asked (wrong file type, unknown run, no data)."""
