"""`RunMember`: what every process of a distributed run (a car, the recorder) is given.

One owner for the scenario as this run sees it: the ``--duration`` override is applied to the
simulation config once, here, and the pre-roll is derived from that config, so the recorder and
the cars agree on both.
"""

from __future__ import annotations

import argparse
import os

import zenoh

from agents.config import preroll_s, with_duration
from bus.config import BusSettings
from bus.session import StopFlag
from formation.process.rt_loop import env_seconds
from formation.process.virtual_clock import ClockMode
from formation.scenario.document import Scenario
from formation.secure.profile import bus_settings

SUPERVISOR_SEEN_S = 10.0  # a supervised process that never sees its launcher stops, s
ENV_RUN_ID = "FORMATION_RUN_ID"
ENV_DURATION = "FORMATION_DURATION_S"


def bus_settings_for(scenario: Scenario, connect: list[str] | None, identity: str = "",
                     args: argparse.Namespace | None = None) -> BusSettings:
    """Defaults < the scenario's [bus] < the environment < flags (``--connect``, ``--mode``,
    ``--pki`` in `args`); `identity` is the certificate name
    (`formation.secure.profile.bus_settings`)."""
    return bus_settings(scenario.bus, identity, connect=connect,
                        mode=getattr(args, "mode", None), pki=getattr(args, "pki", None))


def duration_override(value: float | None) -> float | None:
    """``--duration`` or ``FORMATION_DURATION_S`` (s), if given."""
    if value is not None:
        return float(value)
    text = os.environ.get(ENV_DURATION)
    return env_seconds(ENV_DURATION, text) if text else None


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
    ) -> None:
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
