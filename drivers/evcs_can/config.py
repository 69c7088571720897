"""Configuration of a charging station on CAN (a ``driver: evcs_can`` device entry).

Imports only pydantic, so the site schema validates it without python-can or cantools.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from evdispatch.drivers.config import PolledDeviceModel, Port

#: CAN interfaces a station can be reached through (python-can interface names).
CanInterface = Literal["socketcan", "socketcand", "virtual"]


class EvcsCanDevice(PolledDeviceModel):
    """A charging station on CAN: the python-can interface and channel, the socketcand
    server for ``socketcand``, the DBC (relative to the site file) and the station's node id
    (added to every DBC frame id)."""

    driver: Literal["evcs_can"]
    interface: CanInterface
    channel: str
    host: str | None = None
    port: Port | None = None
    dbc: str = "can/evcs.dbc"
    node_id: Annotated[int, Field(ge=0, le=15)] = 0
