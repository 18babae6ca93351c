"""The vehicle's safety watchdog: stop in lane when the operator falls silent (SPEC, DESIGN
principle 7) or the NMPC fails repeatedly, resume when both are fine again; stop for good
on an estimator fault (:mod:`vehicle_side.safety`: a diverged EKF does not come back).
:func:`run_end` decides when the vehicle's run is over."""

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


def run_end(s_m: float, dy_m: float, s_end_m: float, off_course_m: float, timed_out: bool,
            held: bool) -> tuple[bool, bool, str | None] | None:
    """After a tick at arc length ``s_m`` and cross-track error ``dy_m``: None while the run
    goes on, else (completed, off course, the event's text or None). It ends at ``s_end_m``,
    on ``timed_out``, farther than ``off_course_m`` from the line (0: never) or ``held``
    (standing after an estimator fault)."""
    dy = abs(dy_m)
    off = off_course_m > 0 and dy > off_course_m
    if not (s_m >= s_end_m or timed_out or off or held):
        return None
    text = (f"off course: |dY| = {dy:.1f} m at s = {s_m:.1f} m; run ended" if off
            else f"stopped after an estimator fault at s = {s_m:.1f} m; run ended" if held
            else None)
    return s_m >= s_end_m and not off, off, text


def end_of_run_s(s_end_m: float, track_length_m: float) -> float:
    """Where the run ends, m of arc length: ``s_end_m`` (``vehicle.s_end_m``), or with 0
    half a metre before the track's end; ValueError beyond the track, where the car would
    stand at its end until the time limit."""
    if s_end_m > track_length_m:
        raise ValueError(f"vehicle.s_end_m = {s_end_m:g} m is beyond the track's end "
                         f"({track_length_m:.1f} m)")
    return s_end_m or track_length_m - 0.5
