"""The evaluation protocol every scorer, the report and the benches share.

A sequence is split in time: its first ``reference_fraction`` makes the map (every
``stride``-th reference image), the rest are the queries. A query is **localized** when its
translation error is below ``t_limit_m`` and its rotation error below ``r_limit_deg`` (the
paper's accuracy: 0.1 m and 5°); the accuracy of a set of queries is the share localized.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Protocol:
    t_limit_m: float = 0.1
    r_limit_deg: float = 5.0
    reference_fraction: float = 0.7
    stride: int = 3

    def localized(self, t_err_m: float | np.ndarray | Sequence[float],
                  r_err_deg: float | np.ndarray | Sequence[float]) -> np.ndarray:
        """Which queries are within both limits (a bool array; infinite errors are failures)."""
        return (np.asarray(t_err_m, np.float64) < self.t_limit_m) & (
            np.asarray(r_err_deg, np.float64) < self.r_limit_deg)

    def accuracy(self, t_err_m: np.ndarray | Sequence[float], r_err_deg: np.ndarray | Sequence[float]
                 ) -> float:
        """The share of queries localized (0 for none)."""
        ok = self.localized(t_err_m, r_err_deg)
        return float(ok.mean()) if ok.size else 0.0


PROTOCOL = Protocol()
