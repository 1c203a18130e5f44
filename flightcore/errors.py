"""The project's errors: one root, two kinds, mapped to exit statuses at the CLI edge.

Every error the packages raise on purpose (flightcore, mavio, sim_bridge, companion,
groundstation) is a :class:`QuadformationError` of one of two kinds:

* :class:`UsageError`: a flag, scenario key, file or connection string the user gave is
  unusable. The message is one line naming the bad value; a CLI exits 2.
* :class:`RunError`: the input was fine but the run could not be done or failed (a port in
  use, a process that never answered, a sweep run that raised). One line; a CLI exits 1.

:func:`mavio.cli.run_command` is that edge. Anything else (a ``ValueError`` from a bug
included) is not caught there: it exits 1 with its traceback. Each class also subclasses a
built-in (``ValueError``, ``RuntimeError``, ``OSError`` for the link errors) so callers may
catch either.

The families (the class, then where it lives):

* usage: :class:`FormationError` and its subclasses below (scenarios, formations, graphs, the
  geofence);
  ``mavio.signing.SigningKeyError``; ``mavio.link.LinkAddressError``;
  ``sim_bridge.udp.EndpointAddressError``; ``sim_bridge.radio.RadioConfigError``;
  ``sim_bridge.xbee.XBeeConfigError``; ``sim_bridge.plotting.RunDirError``;
  ``sim_bridge.sweep.SpecError``; ``groundstation.experiment.profile.ProfileError``;
* run: ``mavio.link.LinkOpenError``; ``sim_bridge.udp.EndpointOpenError``;
  ``sim_bridge.sweep_exec.SweepRunError``.
"""

from __future__ import annotations

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class QuadformationError(Exception):
    """Root of every error the project raises on purpose."""


class UsageError(QuadformationError, ValueError):
    """A value the user gave is unusable; the message names it (CLIs exit 2)."""


class RunError(QuadformationError, RuntimeError):
    """A run could not be done or failed at run time; the message says why (CLIs exit 1)."""


class FormationError(UsageError):
    """Base class for configuration errors in the flight core."""


class ConfigError(FormationError):
    """A parameter, scenario key or value is invalid. The message names it."""


class InconsistentFormation(FormationError):
    """Pairwise offsets do not sum to zero around some cycle of the graph."""


class UnstableTopology(FormationError):
    """The topology with these gains has a linear-zone mode that is not Hurwitz."""


class SeparationError(FormationError):
    """Two formation slots are closer than the minimum separation."""


class GeofenceError(FormationError):
    """A reference, or a formation slot about it, is not inside the geofence by its margin."""


def exit_status(exc: BaseException) -> int | None:
    """The exit status a CLI gives ``exc`` (2 usage, 1 run failure), None if it is not ours."""
    if isinstance(exc, UsageError):
        return EXIT_USAGE
    if isinstance(exc, RunError):
        return EXIT_FAIL
    return None
