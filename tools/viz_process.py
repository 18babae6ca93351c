"""``srpt viz`` as a process beside ``srpt run`` over Zenoh (started by :mod:`tools.runner`).

The bridge process subscribes, then creates :data:`READY_FILE` in the run folder; the run
waits for that file (never longer than its timeout) so that the bridge sees the nodes'
first samples.
"""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

READY_FILE = ".viz_ready"


def start_viz_process(run_dir: Path, options, timeout_s: float, env: dict | None = None,
                      ) -> subprocess.Popen | None:
    """Start ``srpt viz`` for the run in ``run_dir`` and wait until it has subscribed.

    Never holds the run back: if the bridge fails or is not ready within ``timeout_s``,
    says so on stderr and returns (the run goes on without, or with a late, bridge).
    """
    ready = run_dir / READY_FILE
    cmd = [sys.executable, "-m", "tools.cli", "viz", "--config", str(run_dir / "config.toml"),
           "--ready-file", str(ready), "--stats", str(run_dir / "viz_stats.json"),
           "--timeout", str(timeout_s), *options.cli_args()]
    with open(run_dir / "viz.stderr", "w") as err:
        proc = subprocess.Popen(cmd, stdout=err, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + timeout_s
    while not ready.exists():
        if proc.poll() is not None:
            print(f"srpt run: the Rerun bridge exited ({proc.returncode}); see "
                  f"{run_dir / 'viz.stderr'}", file=sys.stderr)
            return None
        if time.monotonic() > deadline:
            print("srpt run: the Rerun bridge is not ready; running without waiting for it",
                  file=sys.stderr)
            return proc
        time.sleep(0.02)
    ready.unlink(missing_ok=True)
    return proc


def stop_viz_process(proc: subprocess.Popen, grace_s: float = 15.0) -> None:
    """Let the bridge finish (it exits when the nodes have gone), else stop it."""
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def connectable(ep: str) -> str:
    """A listen endpoint as something to connect to (0.0.0.0 / [::] → loopback)."""
    return ep.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def open_viewer_transport(cfg, connect: tuple[str, ...], mode: str, timeout_s: float):
    """A Zenoh session of the viewer role, retried until ``timeout_s`` (the proxy may still
    be starting)."""
    from common.zenoh_transport import ZenohConfig, ZenohTransport

    zc = ZenohConfig.for_role(cfg.zenoh, "viewer", cfg.run_id, listen=(), connect=connect)
    zc = dataclasses.replace(zc, mode=mode)  # TLS files of the viewer role, if any
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return ZenohTransport(zc)
        except Exception as exc:  # zenoh.ZError: nothing listens there (yet)
            if time.monotonic() > deadline:
                raise TimeoutError(f"viz: cannot reach {list(connect)}: {exc}") from None
            time.sleep(0.1)
