"""Errors a user can cause. Each subclasses a built-in so callers may catch either."""

from __future__ import annotations


class FormationError(ValueError):
    """Base class for configuration errors in the flight core."""


class ConfigError(FormationError):
    """A parameter, scenario key or value is invalid. The message names it."""


class InconsistentFormation(FormationError):
    """Pairwise offsets do not sum to zero around some cycle of the graph."""


class UnstableTopology(FormationError):
    """The topology with these gains has a linear-zone mode that is not Hurwitz."""


class SeparationError(FormationError):
    """Two formation slots are closer than the minimum separation."""
