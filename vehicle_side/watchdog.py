"""The vehicle's safety watchdog: stop in lane when the operator falls silent (SPEC, DESIGN
principle 7) or the NMPC fails repeatedly, resume when both are fine again; stop for good
on an estimator fault (:mod:`vehicle_side.safety`: a diverged EKF does not come back)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Watchdog:
    """Pure: :meth:`check` maps (safe stop now, times) to the next safe-stop decision."""

    timeout_s: float
    """Safe stop when no valid uplink message arrived for longer than this, s."""

    def check(self, safe_stop: bool, t_us: int, last_valid_us: int, nmpc_stop: bool,
              fault: str = "") -> tuple[bool, tuple[str, str] | None]:
        """(safe stop, the (kind, text) of an event if the decision changed).

        ``fault``: the estimator fault latched by the stack ("" if none): a safe stop for
        the rest of the run, whatever the uplink does.
        """
        if fault:
            return True, (None if safe_stop else ("safe_stop", f"{fault}: stopping in lane "
                                                               "for the rest of the run"))
        silent = t_us - last_valid_us > self.timeout_s * 1e6
        if (silent or nmpc_stop) and not safe_stop:
            why = (f"no valid uplink message for {(t_us - last_valid_us) / 1e3:.0f} ms"
                   if silent else "the NMPC failed repeatedly")
            return True, ("safe_stop", f"{why}: stopping in lane")
        if not (silent or nmpc_stop) and safe_stop:
            return False, ("resume", "uplink messages are back: resuming")
        return safe_stop, None
