"""The error of the embedding package."""

from __future__ import annotations

from .._errors import CagejaxError


class EmbeddingError(CagejaxError):
    """A tet mesh that does not embed the cage, or points that are not inside it."""
