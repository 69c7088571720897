"""Configuration of a charging station on CAN (a ``driver: evcs_can`` device entry).

Imports only pydantic, so the site schema validates it without python-can or cantools.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from evdispatch.drivers.config import DeviceKind, PolledDeviceModel, Port

#: CAN interfaces a station can be reached through (python-can interface names).
CanInterface = Literal["socketcan", "socketcand", "virtual"]


class EvcsCanDevice(PolledDeviceModel):
    """A charging station on CAN: the python-can interface and channel, the socketcand
    server for ``socketcand``, the DBC (relative to the site file) and the station's node id
    (added to every DBC frame id)."""

    kind = DeviceKind.EVCS
    simulator = "evdispatch.sim_devices.evcs:EvcsSimulator"

    driver: Literal["evcs_can"]
    interface: CanInterface
    channel: str
    host: str | None = None
    port: Port | None = None
    dbc: str = "can/evcs.dbc"
    node_id: Annotated[int, Field(ge=0, le=15)] = 0

    @property
    def endpoint(self) -> tuple[str, int] | None:
        """The socketcand server (None for socketcan and virtual: no TCP)."""
        if self.interface != "socketcand" or self.port is None:
            return None
        return (self.host or "127.0.0.1", int(self.port))

    @property
    def loopback_key(self) -> tuple | None:
        """Stations on one socketcand server keep sharing one in a simulation, and so do a
        lab's socketcan stations (each keeps its channel); a virtual bus stays in-process."""
        if self.interface == "virtual":
            return None
        return ("can", *self.endpoint) if self.endpoint is not None else ("can",)

    def on_loopback(self, port: int) -> EvcsCanDevice:
        """The station through socketcand on ``127.0.0.1:port`` (a lab's socketcan channel
        becomes a socketcand bus of the same name)."""
        return self.model_copy(update={"interface": "socketcand", "host": "127.0.0.1",
                                       "port": int(port)})

    def where(self) -> str:
        ep = self.endpoint
        return (f"socketcand {ep[0]}:{ep[1]} channel {self.channel}" if ep is not None
                else f"{self.interface} {self.channel}")

    @classmethod
    def site_problems(cls, path: str, raw_device: dict, raw_site: dict) -> list[str]:
        """socketcand needs the server's host and port."""
        if raw_device.get("interface") != "socketcand":
            return []
        return [f"{path}.{key}: required for interface socketcand"
                for key in ("host", "port") if raw_device.get(key) is None]

    def file_problems(self, resolve: Callable[[str], Path]) -> list[tuple[str, str]]:
        """The DBC loads and defines the frames and signals of the codec (when cantools is
        installed: a host without the ``edge`` extra still validates its site)."""
        try:
            from evdispatch.drivers.evcs_can.codec import EvcsCodec
        except ImportError as exc:
            print(f"warning: {self.id}.dbc not checked ({exc})", file=sys.stderr)
            return []
        from evdispatch.errors import EvDispatchError

        try:
            EvcsCodec(resolve(self.dbc))
        except (EvDispatchError, OSError, KeyError, ValueError) as exc:  # KeyError: a signal missing
            return [("dbc", str(exc))]
        return []

#: The device model of this family (the registry reads it).
DEVICE = EvcsCanDevice
