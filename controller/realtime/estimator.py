"""Grid state estimation: linear weighted least squares on rectangular phasors.

Interface (the implementation follows in this module):

``GridEstimator(cfg, net=None).estimate(pmu, pseudo=None, t=None) -> GridEstimate`` with
``pmu`` a mapping bus id -> :class:`evdispatch.messages.PmuMeasurement` (valid ones; a
voltage phasor ``v_pu``/``v_angle_rad`` and any current channel named ``I...`` in
``phasors``), ``pseudo`` a mapping bus id -> :class:`PseudoInjection` for buses without a
PMU (built with :func:`pseudo_injections` from device measurements and the forecast).
``GridEstimate.to_message()`` gives the ``state/grid`` bus message.
"""

from __future__ import annotations

from evdispatch.controller.realtime.types import GridEstimate, PseudoInjection

__all__ = ["GridEstimator", "GridEstimate", "PseudoInjection"]


class GridEstimator:
    """State estimator of one site, built once (network, measurement layout)."""

    def __init__(self, cfg, net=None):
        self.cfg = cfg

    def estimate(self, pmu, pseudo=None, t=None) -> GridEstimate:
        """Estimate the grid state; see the module docstring."""
        raise NotImplementedError
