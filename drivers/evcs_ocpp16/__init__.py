"""OCPP 1.6J charging stations (``driver: evcs_ocpp16``): the central-system driver and the
payload codec it shares with the charge-point simulator."""

from evdispatch.drivers.evcs_ocpp16.driver import DRIVER, EvcsOcpp16Driver, OcppCallError

__all__ = ["DRIVER", "EvcsOcpp16Driver", "OcppCallError"]
