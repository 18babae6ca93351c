"""A Zenoh session for the security tests, run as a process (in a network namespace or not).

``python tests/zenoh_probe.py SPEC.json``: opens the session the spec describes
(:class:`common.zenoh_transport.ZenohConfig` fields), subscribes, declares liveliness tokens,
serves a queryable, puts samples every ``period_s`` for ``put_s`` seconds, optionally queries
once after its puts (a barrier: the reply comes back over the same link after the puts were
routed), keeps listening until ``duration_s`` or until stdin closes, and prints one JSON line:
``{"opened", "error", "zid", "peers", "routers", "received": [[key, payload]], "replies",
"alive": [[key, bool]]}``. It prints ``READY`` (a line of its own) once it is subscribed.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.zenoh_security import TlsFiles  # noqa: E402
from common.zenoh_transport import ZenohConfig, ZenohTransport  # noqa: E402


def main(spec: dict) -> dict:
    session = dict(spec["session"])
    if session.get("tls"):
        session["tls"] = TlsFiles(**session["tls"])
    for k in ("listen", "connect"):
        session[k] = tuple(session.get(k, ()))
    out: dict = {"opened": False, "error": None, "received": [], "replies": [], "alive": []}
    try:
        t = ZenohTransport(ZenohConfig(**session))
    except Exception as exc:  # the refusal is what some tests expect
        out["error"] = f"{type(exc).__name__}: {exc}"
        print("READY", flush=True)
        return out
    out["opened"] = True
    lock = threading.Lock()
    handles = []
    try:
        def on_sample(key, payload):
            with lock:
                out["received"].append([key, payload.decode(errors="replace")])

        for key_expr in spec.get("subscribe", ()):
            handles.append(t.subscribe(key_expr, on_sample))
        for key_expr in spec.get("watch_alive", ()):
            handles.append(t.watch_alive(key_expr, lambda k, a: out["alive"].append([k, a])))
        for key in spec.get("tokens", ()):
            handles.append(t.declare_alive(key))
        if spec.get("serve"):
            handles.append(t.serve(spec["serve"], lambda: b"stats"))
        print("READY", flush=True)
        start = time.monotonic()
        while time.monotonic() - start < spec.get("put_s", 0.0):
            for key, payload in spec.get("put", ()):
                t.publish(key, payload.encode())
            time.sleep(spec.get("period_s", 0.05))
        if spec.get("query"):
            out["replies"] = [r.decode() for r in t.query(spec["query"], timeout_s=3.0)]
        end = start + spec.get("duration_s", 0.0)
        stdin_closed = threading.Event()
        if spec.get("until_stdin_closes"):
            threading.Thread(target=lambda: (sys.stdin.read(), stdin_closed.set()),
                             daemon=True).start()
        while time.monotonic() < end and not stdin_closed.is_set():
            time.sleep(0.02)
        info = t.session.info
        out["zid"] = str(info.zid())
        out["peers"] = [str(z) for z in info.peers_zid()]
        out["routers"] = [str(z) for z in info.routers_zid()]
    finally:
        for h in handles:
            h.close()
        t.close()
    with lock:
        return out


if __name__ == "__main__":
    result = main(json.loads(Path(sys.argv[1]).read_text()))
    print(json.dumps(result), flush=True)
