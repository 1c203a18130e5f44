"""The companion's settings: the scenario's ``[companion]`` table and the resolved Setup.

:class:`CompanionConfig` is the typed ``[companion]`` table (unknown keys refused by name).
:class:`Setup` bundles the raw scenario table, the typed Scenario, the resolved Mission and
the CompanionConfig; a parameter change builds a new Setup from an edited table, so a
change is accepted only if the whole scenario still loads and resolves.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from flightcore import scenario as scen
from flightcore.companion_settings import CompanionConfig
from flightcore.config import set_dotted
from flightcore.scenario import Mission, Scenario

__all__ = ["CompanionConfig", "Setup"]


@dataclass(frozen=True)
class Setup:
    """A scenario as the companion flies it: raw table, typed scenario, mission, config."""

    table: dict
    scenario: Scenario
    mission: Mission
    config: CompanionConfig

    @classmethod
    def from_table(cls, table: dict) -> "Setup":
        """Build and resolve; raises FormationError subclasses naming the bad value."""
        sc = scen.from_table(table)
        return cls(table, sc, sc.resolve(), sc.companion)

    @classmethod
    def load(cls, name_or_file: str, overrides: list[str] | tuple[str, ...] = ()) -> "Setup":
        """A built-in scenario name or a TOML file, with ``--set KEY=VALUE`` overrides."""
        table = scen.apply_overrides(scen.raw_table(name_or_file), list(overrides))
        return cls.from_table(table)

    def with_value(self, key: str, value) -> "Setup":
        """A new Setup with the dotted scenario ``key`` set to ``value`` (self is unchanged)."""
        table = copy.deepcopy(self.table)
        set_dotted(table, key, value)
        return Setup.from_table(table)
