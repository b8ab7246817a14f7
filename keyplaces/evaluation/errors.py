"""Errors of the evaluation: inputs that cannot be compared, named with what was expected."""

from keyplaces.core.errors import KeyplacesError


class EvaluationError(KeyplacesError):
    """Two inputs cannot be evaluated against each other (association, shapes, too few poses)."""


class AlignmentError(EvaluationError):
    """The trajectories cannot be aligned (too few or degenerate positions)."""
