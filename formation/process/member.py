"""`RunMember`: what every process of a distributed run (a car, the recorder) is given.

One owner for the scenario as this run sees it: the ``--duration`` override is applied to the
simulation config once, here, and the pre-roll is derived from that config, so the recorder and
the cars agree on both.
"""

from __future__ import annotations

import argparse

import zenoh

from agents.config import preroll_s, with_duration
from bus.config import BusSettings
from bus.session import StopFlag
from formation.process.virtual_clock import ClockMode
from formation.scenario.document import Scenario
from formation.secure.profile import bus_settings
from formation.settings import Settings, default_settings

SUPERVISOR_SEEN_S = 10.0  # a supervised process that never sees its launcher stops, s


def bus_settings_for(scenario: Scenario, settings: Settings, identity: str = "",
                     args: argparse.Namespace | None = None) -> BusSettings:
    """Defaults < the scenario's [bus] < the environment (`settings`) < flags (``--connect``,
    ``--mode``, ``--pki`` in `args`); `identity` is the certificate name
    (`formation.secure.profile.bus_settings`)."""
    return bus_settings(scenario.bus, identity, settings, connect=getattr(args, "connect", None),
                        mode=getattr(args, "mode", None), pki=getattr(args, "pki", None))


def duration_override(flag: float | None, settings: Settings) -> float | None:
    """``--duration`` if given, else ``FORMATION_DURATION_S`` (s), else None."""
    return float(flag) if flag is not None else settings.duration_s


class RunMember:
    """Scenario, run id, session, stop flag, supervision and clock of one run's process.

    Parameters
    ----------
    scenario : the validated scenario.
    run_id : the run's id (keys of the run).
    session : an open Zenoh session.
    stop : set by signals (and by a ``stop`` message or a lost launcher).
    supervised : stop when the launcher's liveliness token disappears.
    duration_s : overrides the scenario's duration when given, s.
    clock_mode : ``"real"`` or ``"virtual"``.
    lease_s : the session's transport lease, s (``bus.liveliness.BusLink``: execution gaps).
    settings : the process's settings (its environment); None: every default.
    """

    def __init__(
        self,
        scenario: Scenario,
        run_id: str,
        session: zenoh.Session,
        stop: StopFlag,
        supervised: bool,
        duration_s: float | None,
        clock_mode: ClockMode,
        lease_s: float = 1.0,
        settings: Settings | None = None,
    ) -> None:
        self.settings = default_settings() if settings is None else settings
        self.scenario = scenario
        self.clock_mode = clock_mode
        self.run_id = run_id
        self.session = session
        self.stop = stop
        self.supervised = supervised
        self.lease_s = float(lease_s)
        self.sim = with_duration(scenario.to_sim_config(), duration_s)
        self.duration_s = self.sim.timing.duration_s
        self.preroll_s = preroll_s(self.sim)
