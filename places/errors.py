"""Errors of the place stage: a caller's malformed topic mixtures or word counts."""

from keyplaces.core.errors import KeyplacesError


class PlaceInputError(KeyplacesError):
    """Topic mixtures, counts or document ids handed to place discovery are malformed."""
