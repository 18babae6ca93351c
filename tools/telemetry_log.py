"""Telemetry recorder: the run's telemetry side channel into ``telemetry.log`` in the run folder.

The nodes publish telemetry (``common.runtime.Node.telemetry``: the NMPC's predicted path and
solve time, the operator's look-ahead point, the EKF's standard deviations, ...) on a side
channel that nothing writes to disk by default (DESIGN principle 6). ``srpt run --mcap``
starts this recorder so that the run folder holds it, and ``srpt export`` can put the NMPC's
path into the MCAP file. The file has the format of the nodes' logs
(:func:`common.runtime.read_log`): records ``[t_send_us, "tel", key, payload]``.

The recorder only subscribes; it never publishes and never holds a node back.
"""

from __future__ import annotations

from pathlib import Path

from common import keys
from common.messages import DecodeError, Telemetry, decode
from common.runtime import RunLog
from common.transport import Transport

TELEMETRY_LOG = "telemetry.log"


class TelemetryRecorder:
    """Subscribe to every telemetry key of ``run_id`` and append the samples to the log."""

    def __init__(self, run_dir: Path, run_id: str, transport: Transport):
        self.log = RunLog(run_dir / TELEMETRY_LOG)
        self.samples = 0
        self.rejected = 0
        self._handle = transport.subscribe(keys.telemetry(run_id), self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:  # runs in the sender's thread
        try:
            msg = decode(payload)
        except DecodeError:
            self.rejected += 1
            return
        if not isinstance(msg, Telemetry):
            self.rejected += 1
            return
        self.log.write(msg.t_send_us, "tel", key, payload)
        self.samples += 1

    def close(self) -> dict:
        self._handle.close()
        self.log.close()
        return {"samples": self.samples, "rejected": self.rejected}
