"""What a simulator is built from: the site, the shared clock and what devices share.

Each device family's simulator has ``for_device(device, context)``, so the site twin builds
every simulator the same way, from the family named by the device model's ``simulator``,
without knowing any protocol.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from evdispatch.clock import SimClock


@dataclasses.dataclass
class SimContext:
    """The site facts and shared state the simulators of one site are built with.

    Attributes
    ----------
    site : SiteConfig
    clock : SimClock
        Shared by every simulator and the plant.
    sessions : mapping of str to sequence
        EV visits per station id.
    config_dir : Path or None
        The site file's folder (register maps, DBC and certificates are relative to it).
    lockstep_tx_period_s : float
        On a manual clock: how often a station sends its full status [s, wall clock].
    shared : dict
        Servers several devices share, by endpoint (the socketcand server of CAN stations
        on one host:port); the twin starts them before the simulators.
    """

    site: Any
    clock: SimClock
    sessions: Mapping[str, Sequence] = dataclasses.field(default_factory=dict)
    config_dir: Path | None = None
    lockstep_tx_period_s: float = 0.2
    shared: dict = dataclasses.field(default_factory=dict)

    def resource(self, device_id: str):
        """The resource entry of a device (same id)."""
        return self.site.resource(device_id)

    def visits(self, device_id: str) -> Sequence:
        return self.sessions.get(device_id, ())
