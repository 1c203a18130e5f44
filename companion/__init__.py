"""Vehicle i's companion process: the formation law between its flight controller and the radio.

Public API: :class:`companion.vehicle.Companion` (the state machine, no I/O),
:class:`companion.runner.Runner` (the select loop over links opened by the caller),
:class:`companion.config.Setup` / :class:`companion.config.CompanionConfig`, the parameter
table :data:`companion.params.PARAMS`, and the ``companion`` CLI (:func:`companion.cli.main`).
See docs/companion.md and docs/parameters.md.
"""
