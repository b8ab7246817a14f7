"""Errors of the topic stage: a caller's malformed documents or vocabulary updates."""

from keyplaces.core.errors import KeyplacesError


class TopicInputError(KeyplacesError):
    """Documents or a vocabulary update handed to the topic model are malformed."""
