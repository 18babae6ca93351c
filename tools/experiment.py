"""The paper's experiment (§5) as data: the grid of its 14 runs.

:data:`EXPERIMENT_GRID` lists the runs of the paper's results section: the look-ahead
driver (lad), SRPT on the actual states (srpt-actual) and SRPT on the EKF's estimate with
noise sets 1–5 (srpt-ekf, paper modes (ii)–(vi)), each with no delay and with the paper's
delay, seed 1. ``srpt experiment paper`` runs them through the sweep engine
(``tools/sweep.py``, preset ``paper-grid``) and :mod:`tools.reports.experiment` turns their
folders into the results table and figures.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ExperimentCase:
    """One run of the paper's grid: the run settings that differ between runs."""

    mode: str
    """lad, srpt-actual or srpt-ekf (``RunConfig.mode``)."""
    delay: str
    """Link preset: "none" or "paper" (``RunConfig.delay``)."""
    noise_set: int | None = None
    """srpt-ekf: the noise set 1–5 (``RunConfig.noise_set``); None otherwise."""
    seed: int = 1

    @property
    def name(self) -> str:
        """A short unique name, usable as a run id: ``srpt-ekf-n3-paper-s1``."""
        ns = f"-n{self.noise_set}" if self.noise_set is not None else ""
        return f"{self.mode}{ns}-{self.delay}-s{self.seed}"

    def settings(self) -> dict[str, object]:
        """The ``RunConfig`` keys of this case (for ``load_config(**settings)``)."""
        out: dict[str, object] = {"mode": self.mode, "delay": self.delay, "seed": self.seed}
        if self.noise_set is not None:
            out["noise_set"] = self.noise_set
        return out


EXPERIMENT_GRID: tuple[ExperimentCase, ...] = tuple(
    ExperimentCase(mode, delay, ns)
    for mode, ns in [("lad", None), ("srpt-actual", None)]
    + [("srpt-ekf", k) for k in range(1, 6)]
    for delay in ("none", "paper"))
"""The paper's grid (§5): lad, srpt-actual, srpt-ekf noise sets 1–5, each with delay
"none" and "paper"; seed 1. 14 runs."""
