"""Tracking moving objects (the evader among people) with the JPDA filter.

Split along the math as Stone Soup splits it: the exact association marginals
(:mod:`.jpda`), the motion model and prediction, the JPDA update, track management
(initiation, confirmation, deletion), and the laser's moving-object measurements.
"""

from agent.estimation.tracking.jpda import jpda_marginals

__all__ = ["jpda_marginals"]
