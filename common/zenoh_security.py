"""Zenoh transport security: mTLS files, access control by role, the session's JSON5 settings.

Pure functions, no ``zenoh`` import: :func:`session_json5` turns a node's settings into the
``{json5 path: value}`` pairs that :meth:`common.zenoh_transport.ZenohConfig.to_zenoh`
inserts into a ``zenoh.Config``, so what a session is told can be checked without opening
one.

Trust (issue 13, item 4). Every node holds a certificate signed by the run's CA (``srpt
certs init DIR``) whose common name is its role (:data:`ROLES`). With mTLS, a session
accepts links only from holders of a certificate of that CA, and a node connecting to
``tls/HOST:PORT`` checks that the certificate it is shown names HOST. The access control
(ACL) is enforced by each instance on its own links (ingress: what a remote may send it;
egress: what it sends a remote), by the remote's certificate CN:

- the proxy's session is the hub where vehicle, operator and viewers connect; its ACL is
  the one that matters: a vehicle may put only ``down/tx/**`` and its own telemetry and
  events, and hold only its own liveliness token; the operator the same with ``up/tx/**``;
  a viewer may subscribe to the run's keys and query the proxy's statistics, never put or
  hold a token. Whatever a role may not send is dropped on arrival and never routed on.
- the vehicle's, operator's and viewer's sessions carry the mirror image with the proxy
  (CN ``netem``) as the only subject: they accept from the proxy only what the proxy may
  send them (``up/rx/**`` to the vehicle, ``down/rx/**`` to the operator, its own token
  and its relays ``alive/relay/**``), so even a certified viewer that impersonates the
  proxy's address cannot feed them a reference.

Anything not allowed is denied (``default_permission = "deny"``), other CNs included.
The ACL authenticates links, not messages: the proxy itself can still forge, delay or drop
(messages are authenticated end to end by items 1-3 of issue 13).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import keys

ROLES = ("vehicle", "operator", "netem", "viewer")
"""Certificate roles = node names = the CNs the ACL knows."""
PROXY = "netem"
CA_FILE = "ca.pem"
PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream", "vsock")
"""Zenoh link protocols an endpoint may name."""
TLS_PROTOCOLS = ("tls", "quic")
MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
"""The message kinds of Zenoh 1.x's ACL (``AclMessage`` in zenoh-config)."""
_PATH = re.compile(r"^[A-Za-z0-9_]+(/[A-Za-z0-9_]+)*$")
_SECRET = re.compile(r"(^|/)(password|[a-z_]*_base64|[a-z_]*private_key_pem)$")


def cert_file(role: str) -> str:
    return f"{keys.check_chunk(role, 'role')}.pem"


def key_file(role: str) -> str:
    return f"{keys.check_chunk(role, 'role')}-key.pem"


@dataclass(frozen=True)
class TlsFiles:
    """Paths of a node's mTLS files: the CA's certificate, the node's certificate and key."""

    ca: str
    cert: str
    key: str

    def check(self, where: str) -> TlsFiles:
        """Self, or FileNotFoundError naming every file that is missing."""
        missing = [f"{what} {p}" for what, p in (("CA certificate", self.ca),
                                                  ("certificate", self.cert),
                                                  ("private key", self.key))
                   if not Path(p).expanduser().is_file()]
        if missing:
            raise FileNotFoundError(f"{where}: TLS file(s) not found: {', '.join(missing)} "
                                    "(make them with `srpt certs init DIR`)")
        return self


def tls_files(tls_dir: str, role: str, ca: str = "", cert: str = "",
              key: str = "") -> TlsFiles | None:
    """The role's files: explicit paths, else ``tls_dir/{ca.pem, ROLE.pem, ROLE-key.pem}``;
    None without TLS (no directory and no explicit path)."""
    if not (tls_dir or ca or cert or key):
        return None
    base = Path(tls_dir) if tls_dir else None

    def pick(explicit: str, name: str, what: str) -> str:
        if explicit:
            return explicit
        if base is None:
            raise ValueError(f"{role}: TLS needs the {what} too (give it, or zenoh.tls_dir)")
        return str(base / name)

    return TlsFiles(ca=pick(ca, CA_FILE, "CA certificate (ca)"),
                    cert=pick(cert, cert_file(role), "certificate (cert)"),
                    key=pick(key, key_file(role), "private key (key)"))


def check_endpoint(ep: Any, where: str, tls: bool) -> str:
    """``ep`` if it is a Zenoh endpoint ``PROTO/ADDRESS`` (with ``HOST:PORT`` for the IP
    protocols, port 0-65535) and uses TLS when ``tls``; else ValueError naming it."""
    if not isinstance(ep, str) or "/" not in ep:
        raise ValueError(f"{where}: endpoint {ep!r} must look like tcp/127.0.0.1:7447")
    proto, _, addr = ep.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]  # per-endpoint options and metadata
    if proto not in PROTOCOLS:
        raise ValueError(f"{where}: endpoint {ep!r}: unknown protocol {proto!r} "
                         f"(one of {', '.join(PROTOCOLS)})")
    if proto in ("tcp", "tls", "udp", "quic", "ws"):
        host, sep, port = addr.rpartition(":")
        if not (sep and host and port.isdigit() and int(port) <= 65535):
            raise ValueError(f"{where}: endpoint {ep!r} must be {proto}/HOST:PORT "
                             "with a port 0-65535")
    if tls and proto not in TLS_PROTOCOLS:
        raise ValueError(f"{where}: endpoint {ep!r} is not TLS, but TLS is on "
                         f"(zenoh.tls_dir or a certificate is set): use tls/{addr}")
    return ep


def check_passthrough(extra: Any, where: str = "zenoh.json5") -> dict[str, Any]:
    """``extra`` if it is a table of Zenoh json5 paths → JSON values that holds no secret
    inline (a secret in the run file would be copied into every run folder)."""
    if not isinstance(extra, dict):
        raise ValueError(f"{where} must be a table of json5 path = value")
    for path, value in extra.items():
        if not isinstance(path, str) or not _PATH.fullmatch(path):
            raise ValueError(f"{where}: bad json5 path {path!r} (like transport/link/tx/lease)")
        if _SECRET.search(path):
            raise ValueError(f"{where}: {path} would copy a secret into config.toml; "
                             "give Zenoh a file path instead")
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {path}: value {value!r} is not JSON") from None
    return extra


# --- access control ----------------------------------------------------------------------
def _grants(run_id: str, role: str) -> tuple[list[tuple[tuple[str, ...], list[str]]],
                                              list[tuple[tuple[str, ...], list[str]]]]:
    """What ``role`` may send to the proxy and what the proxy may send it, from the key
    layout of :mod:`common.keys`: two lists of (messages, key expressions)."""
    root = f"{keys.ROOT}/{keys.check_chunk(run_id, 'run id')}"
    alive = [keys.alive(run_id)]
    if role in ("vehicle", "operator"):
        mine, theirs = (keys.DOWN, keys.UP) if role == "vehicle" else (keys.UP, keys.DOWN)
        published = [f"{root}/{mine}/{keys.TX}/**", keys.telemetry(run_id, role),
                     keys.event(run_id, role)]
        received = [f"{root}/{theirs}/{keys.RX}/**"]
        sends = [(("put",), published),
                 (("liveliness_token",), [keys.alive(run_id, role)]),
                 (("declare_subscriber",), received),
                 (("declare_liveliness_subscriber", "liveliness_query"), alive)]
        receives = [(("put",), received),
                    # the proxy's token and its relays of the others' (netem.proxy)
                    (("liveliness_token",), [keys.alive(run_id, PROXY),
                                             f"{root}/alive/relay/**"]),
                    (("declare_subscriber",), published),  # the proxy's and viewers' interest
                    (("declare_liveliness_subscriber", "liveliness_query"), alive)]
    elif role == "viewer":
        stats = [keys.netem_stats(run_id)]
        sends = [(("declare_subscriber",), [f"{root}/**"]),
                 (("declare_liveliness_subscriber", "liveliness_query"), alive),
                 (("query",), stats)]
        receives = [(("put",), [f"{root}/**"]),
                    (("liveliness_token",), alive),
                    (("declare_queryable", "reply"), stats)]
    else:
        raise ValueError(f"no access rules for role {role!r} (one of vehicle, operator, "
                         "viewer; the proxy is the hub)")
    return sends, receives


def access_control(run_id: str, role: str) -> dict[str, Any]:
    """Zenoh 1.x ``access_control`` settings of ``role``'s session (see the module text):
    on the proxy (``netem``) one subject per other role, on the others the proxy alone."""
    rules, subjects, policies = [], [], []

    def add(subject: str, cn: str, ingress, egress):
        subjects.append({"id": subject, "cert_common_names": [cn]})
        ids = []
        for flow, grants in (("ingress", ingress), ("egress", egress)):
            for i, (messages, key_exprs) in enumerate(grants):
                rule_id = f"{subject}-{flow}-{i}"
                rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                              "messages": list(messages), "key_exprs": list(key_exprs)})
                ids.append(rule_id)
        policies.append({"id": subject, "rules": ids, "subjects": [subject]})

    if role == PROXY:
        for other in ("vehicle", "operator", "viewer"):
            sends, receives = _grants(run_id, other)
            add(other, other, ingress=sends, egress=receives)
    else:
        sends, receives = _grants(run_id, role)
        add(PROXY, PROXY, ingress=receives, egress=sends)
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --- the session -------------------------------------------------------------------------
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}
"""Zenoh's ``connect/retry`` for every session: first retry after 50 ms, then doubling up
to 1 s (Zenoh's defaults: 1 s up to 4 s)."""


def session_json5(mode: str = "peer", listen: tuple[str, ...] = (),
                  connect: tuple[str, ...] = (), multicast_scouting: bool = False,
                  gossip_scouting: bool = False, tls: TlsFiles | None = None,
                  acl: dict[str, Any] | None = None,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """``{json5 path: value}`` of a session, in insertion order; ``extra`` comes last and so
    has the last word. With ``tls``: mTLS on every link (the same certificate whether the
    node listens or connects) and no other link protocol accepted."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, not {mode!r}")
    for ep in (*listen, *connect):
        check_endpoint(ep, f"zenoh {mode}", tls is not None)
    out: dict[str, Any] = {
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "scouting/multicast/enabled": multicast_scouting,
        "scouting/gossip/enabled": gossip_scouting,
        # a connect that fails because the listener is not up yet (the three node processes
        # start at once) is retried after 50 ms, not Zenoh's default 1 s
        "connect/retry": dict(CONNECT_RETRY),
    }
    if tls is not None:
        ca, cert, key = (str(Path(p).expanduser()) for p in (tls.ca, tls.cert, tls.key))
        out.update({
            "transport/link/protocols": list(TLS_PROTOCOLS),
            "transport/link/tls/root_ca_certificate": ca,
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/listen_certificate": cert,
            "transport/link/tls/listen_private_key": key,
            "transport/link/tls/connect_certificate": cert,
            "transport/link/tls/connect_private_key": key,
            "transport/link/tls/verify_name_on_connect": True,
        })
    if acl is not None:
        if tls is None:
            raise ValueError("access control needs mTLS: its subjects are certificate names")
        out["access_control"] = acl
    out.update(check_passthrough(extra or {}))
    return out
