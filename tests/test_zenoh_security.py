"""The [zenoh] run-file section, the generated TLS/ACL JSON5 config and `srpt certs init`."""

from __future__ import annotations

import dataclasses
import json
import stat
import threading
import time
import tomllib

import pytest

from common import keys
from common.config import RunConfig, build, load_config, to_toml
from common.zenoh_security import MESSAGES, TlsFiles, access_control, session_json5
from common.zenoh_transport import ZenohConfig, ZenohTransport
from tools import runner
from tools.cli import main as cli_main
from tools.cmd_certs import make_certs

RUN = "r1"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    make_certs(d)
    return d


def allowed(acl: dict, cn: str, flow: str, message: str, key: str) -> bool:
    """Zenoh's decision for a concrete key (default deny, allow rules only): a rule of a
    policy whose subject names ``cn`` includes ``key``."""
    subjects = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        if subjects & set(policy["subjects"]):
            for rule in map(rules.__getitem__, policy["rules"]):
                if (flow in rule["flows"] and message in rule["messages"]
                        and any(keys.matches(k, key) for k in rule["key_exprs"])):
                    return True
    return False


# --- the generated access control --------------------------------------------------------
def test_proxy_acl_follows_the_key_layout():
    acl = access_control(RUN, "netem")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert {m for r in acl["rules"] for m in r["messages"]} <= set(MESSAGES)
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "vehicle": ["vehicle"], "operator": ["operator"], "viewer": ["viewer"]}
    assert all(set(p["rules"]) <= set(ids) for p in acl["policies"])
    s = lambda d, side, kind: keys.stream(RUN, d, side, kind)  # noqa: E731
    put = lambda cn, key: allowed(acl, cn, "ingress", "put", key)  # noqa: E731
    # vehicle: only down/tx and its own telemetry / events
    assert put("vehicle", s("down", "tx", "state")) and put("vehicle", s("down", "tx", "clock"))
    assert put("vehicle", keys.telemetry(RUN, "vehicle", "pose"))
    assert put("vehicle", keys.event(RUN, "vehicle"))
    for key in (s("up", "tx", "ref"), s("up", "rx", "ref"), s("down", "rx", "delivery"),
                keys.telemetry(RUN, "operator", "x"), keys.event(RUN, "operator"),
                "srpt/other-run/down/tx/state", keys.netem_stats(RUN)):
        assert not put("vehicle", key), key
    # operator: the mirror image
    assert put("operator", s("up", "tx", "ref")) and put("operator", s("up", "tx", "steer"))
    assert not put("operator", s("down", "tx", "state"))
    assert not put("operator", s("down", "rx", "delivery"))
    # viewers: subscribe only
    for message in ("put", "delete", "liveliness_token", "declare_queryable", "reply"):
        for key in (s("up", "tx", "ref"), s("up", "rx", "ref"), keys.alive(RUN, "operator")):
            assert not allowed(acl, "viewer", "ingress", message, key)
    assert allowed(acl, "viewer", "ingress", "declare_subscriber", keys.telemetry(RUN, "x", "y"))
    assert allowed(acl, "viewer", "ingress", "query", keys.netem_stats(RUN))
    # liveliness: each node only its own token
    tok = lambda cn, node, relay=False: allowed(  # noqa: E731
        acl, cn, "ingress", "liveliness_token", keys.alive(RUN, node, relay))
    assert tok("vehicle", "vehicle") and tok("operator", "operator")
    assert not tok("vehicle", "operator") and not tok("vehicle", "vehicle", relay=True)
    relayed = lambda cn, node, relay: allowed(  # noqa: E731
        acl, cn, "egress", "liveliness_token", keys.alive(RUN, node, relay))
    assert relayed("vehicle", "operator", True) and relayed("vehicle", "netem", False)
    assert not relayed("vehicle", "operator", False)  # only the proxy's relay of it
    assert relayed("viewer", "operator", False)
    # egress: the proxy sends the vehicle up/rx only, the operator down/rx only
    assert allowed(acl, "vehicle", "egress", "put", s("up", "rx", "ref"))
    assert not allowed(acl, "vehicle", "egress", "put", s("up", "tx", "ref"))
    assert not allowed(acl, "vehicle", "egress", "put", s("down", "rx", "delivery"))
    assert allowed(acl, "operator", "egress", "put", s("down", "rx", "delivery"))
    # another CN (another run's certificate, a typo) gets nothing
    assert not put("netem", s("down", "tx", "state"))
    assert not put("intruder", s("down", "tx", "state"))


def test_node_acl_accepts_only_what_the_proxy_may_send():
    veh = access_control(RUN, "vehicle")
    assert [s["cert_common_names"] for s in veh["subjects"]] == [["netem"]]
    assert allowed(veh, "netem", "ingress", "put", keys.stream(RUN, "up", "rx", "ref"))
    assert not allowed(veh, "netem", "ingress", "put", keys.stream(RUN, "up", "tx", "ref"))
    assert not allowed(veh, "viewer", "ingress", "put", keys.stream(RUN, "up", "rx", "ref"))
    assert allowed(veh, "netem", "egress", "put", keys.stream(RUN, "down", "tx", "state"))
    # the vehicle's own rules are the proxy's rules for the vehicle, flows swapped
    hub = access_control(RUN, "netem")
    for flow, other in (("ingress", "egress"), ("egress", "ingress")):
        for message in MESSAGES:
            for key in (keys.stream(RUN, "up", "rx", "ref"), keys.stream(RUN, "down", "tx", "x"),
                        keys.alive(RUN, "vehicle"), keys.alive(RUN, "netem"),
                        keys.telemetry(RUN, "vehicle", "c")):
                assert (allowed(veh, "netem", flow, message, key)
                        == allowed(hub, "vehicle", other, message, key)), (flow, message, key)
    with pytest.raises(ValueError, match="role"):
        access_control(RUN, "car")


def test_session_json5_with_tls_and_acl(tmp_path):
    files = TlsFiles(ca="/c/ca.pem", cert="/c/vehicle.pem", key="/c/vehicle-key.pem")
    acl = access_control(RUN, "vehicle")
    j = session_json5("peer", (), ("tls/10.0.0.1:7447",), tls=files, acl=acl,
                      extra={"transport/link/tx/lease": 3000})
    assert j["mode"] == "peer" and j["connect/endpoints"] == ["tls/10.0.0.1:7447"]
    assert j["transport/link/protocols"] == ["tls", "quic"]
    assert j["transport/link/tls/root_ca_certificate"] == "/c/ca.pem"
    assert j["transport/link/tls/enable_mtls"] is True
    assert j["transport/link/tls/connect_certificate"] == "/c/vehicle.pem"
    assert j["transport/link/tls/listen_private_key"] == "/c/vehicle-key.pem"
    assert j["access_control"] == acl and list(j)[-1] == "transport/link/tx/lease"
    # Zenoh's own parser takes all of it (it rejects unknown fields in ACL rules)
    zc = ZenohConfig(connect=("tls/10.0.0.1:7447",), tls=files, access_control=acl)
    got = json.loads(zc.to_zenoh().get_json("access_control"))
    assert got["enabled"] and len(got["rules"]) == len(acl["rules"])
    with pytest.raises(ValueError, match="not TLS"):
        session_json5("peer", ("tcp/127.0.0.1:1",), tls=files)
    with pytest.raises(ValueError, match="needs mTLS"):
        session_json5("peer", acl=acl)
    assert "access_control" not in session_json5("peer")
    # a JSON5 file to start from: ours are inserted over it, the passthrough over both
    f = tmp_path / "zenoh.json5"
    f.write_text('{ metadata: { name: "car" }, mode: "router", // ours win\n}')
    zc = ZenohConfig(json5_file=str(f), extra={"transport/link/tx/lease": 3000})
    z = zc.to_zenoh()
    assert json.loads(z.get_json("metadata")) == {"name": "car"}
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("transport/link/tx/lease")) == 3000
    assert "transport/link/tls/root_ca_certificate" not in session_json5("peer")


# --- the run file's [zenoh] section ------------------------------------------------------
def test_zenoh_section_settings_and_errors(tmp_path):
    cfg = load_config(None, ["zenoh.tls_dir=certs", "zenoh.acl=true",
                             "zenoh.vehicle.key=/secure/v.pem", "zenoh.proxy.mode=router"])
    z = cfg.zenoh
    assert z.tls and z.proxy.listen == ("tls/127.0.0.1:7447",)  # defaults follow TLS
    assert z.vehicle.connect == ("tls/127.0.0.1:7447",) and z.default_endpoints()
    assert z.tls_files("vehicle") == TlsFiles("certs/ca.pem", "certs/vehicle.pem",
                                              "/secure/v.pem")
    assert z.tls_files("proxy").cert == "certs/netem.pem"
    assert load_config().zenoh.tls_files("vehicle") is None
    bad = {
        "zenoh.acl=true": "acl needs mTLS",
        "zenoh.vehicle.mode=router": "zenoh.vehicle.mode must be peer or client",
        "zenoh.proxy.mode=client": "zenoh.proxy.mode",
        'zenoh.vehicle.connect=["tcp/127.0.0.1:99999"]': "zenoh.vehicle.connect.*99999",
        'zenoh.operator.connect=["carrier-pigeon/x"]': "zenoh.operator.connect.*protocol",
        "zenoh.proxy.cert=/x/n.pem": "zenoh.netem: TLS needs the CA certificate",
        "zenoh.json5.transport/auth/usrpwd/password=hunter2": "secret",
        "zenoh.json5.transport/link/tls/listen_private_key_base64=abc": "secret",
        "zenoh.json5.transport/auth/pubkey/private_key_pem=abc": "secret",
        "zenoh.mtls=true": r"unknown setting\(s\) in \[zenoh\]: mtls",
        "zenoh.vehicle.certificate=x": r"unknown setting\(s\) in \[zenoh.vehicle\]",
    }
    for override, message in bad.items():
        with pytest.raises(ValueError, match=message):
            load_config(None, [override])
    with pytest.raises(ValueError, match="zenoh.vehicle.connect.*not TLS.*tls/10.0.0.1:7447"):
        load_config(None, ["zenoh.tls_dir=c", 'zenoh.vehicle.connect=["tcp/10.0.0.1:7447"]'])
    with pytest.raises(ValueError, match="access_control while zenoh.acl"):
        load_config(None, ["zenoh.tls_dir=c", "zenoh.acl=true",
                           "zenoh.json5.access_control/enabled=false"])


def test_config_toml_round_trip_keeps_paths_not_keys(tmp_path, certs):
    cfg = load_config(None, [f"zenoh.tls_dir={json.dumps(str(certs))}", "zenoh.acl=true",
                             "zenoh.json5.transport/link/tx/lease=3000",
                             'zenoh.json5.metadata={name = "car", tags = [{a = 1}]}'],
                      out_dir=str(tmp_path / "runs"), transport="zenoh")
    cfg2, run_dir = runner.prepare_run(cfg)
    text = (run_dir / "config.toml").read_text()
    assert build(RunConfig, tomllib.loads(text)) == cfg2
    assert '"transport/link/tx/lease" = 3000' in text and str(certs) in text
    assert cfg2.zenoh.proxy.listen[0].startswith("tls/127.0.0.1:")  # a fresh port, TLS
    for name in ("vehicle-key.pem", "netem-key.pem", "ca-key.pem"):
        body = (certs / name).read_text().splitlines()[1]
        assert body not in text and "PRIVATE KEY" not in text
    assert build(RunConfig, tomllib.loads(to_toml(load_config()))) == load_config()


def test_missing_tls_files_are_named(tmp_path):
    z = load_config(None, [f"zenoh.tls_dir={json.dumps(str(tmp_path))}"]).zenoh
    with pytest.raises(FileNotFoundError, match=r"zenoh.vehicle: .*vehicle.pem.*vehicle-key"):
        ZenohConfig.for_role(z, "vehicle", RUN)
    with pytest.raises(FileNotFoundError, match="netem.pem"):
        z.check_files()
    cfg = load_config(None, [f"zenoh.tls_dir={json.dumps(str(tmp_path))}"],
                      out_dir=str(tmp_path / "runs"))
    with pytest.raises(FileNotFoundError, match="ca.pem"):  # before any node starts
        runner.prepare_run(cfg)
    assert not (tmp_path / "runs").exists()


def test_for_role_builds_each_session(certs):
    z = load_config(None, [f"zenoh.tls_dir={json.dumps(str(certs))}", "zenoh.acl=true"]).zenoh
    proxy = ZenohConfig.for_role(z, "netem", RUN)
    assert proxy.listen == ("tls/127.0.0.1:7447",) and proxy.tls.cert.endswith("netem.pem")
    assert {s["id"] for s in proxy.access_control["subjects"]} == {"vehicle", "operator",
                                                                  "viewer"}
    assert ZenohConfig.for_role(z, "proxy", RUN) == proxy
    viewer = ZenohConfig.for_role(z, "viewer", RUN, connect=("tls/127.0.0.1:1",))
    assert viewer.mode == "client" and viewer.tls.key.endswith("viewer-key.pem")
    plain = ZenohConfig.for_role(load_config().zenoh, "vehicle", RUN)
    assert plain.tls is None and plain.access_control is None


# --- srpt certs init ---------------------------------------------------------------------
def test_certs_init(tmp_path, capsys):
    from cryptography import x509

    d = tmp_path / "pki"
    assert cli_main(["certs", "init", str(d), "--san", "car.example", "--san", "10.1.2.3"]) == 0
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for role in ("vehicle", "operator", "netem", "viewer"):
        cert = x509.load_pem_x509_certificate((d / f"{role}.pem").read_bytes())
        cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
        assert cn == role
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["car.example"]
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.1.2.3"]
        assert stat.S_IMODE((d / f"{role}-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((d / "ca-key.pem").stat().st_mode) == 0o600
    before = (d / "vehicle.pem").read_bytes()
    capsys.readouterr()
    assert cli_main(["certs", "init", str(d)]) == 2  # refuses, names the files
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (d / "vehicle.pem").read_bytes() == before
    assert cli_main(["certs", "init", str(d), "--force"]) == 0
    assert (d / "vehicle.pem").read_bytes() != before


# --- enforcement on the nodes' side (loopback) -------------------------------------------
def test_vehicle_drops_rx_from_a_certified_impersonator(certs):
    """A viewer certificate also names 127.0.0.1, so a viewer can pose as the proxy there;
    the vehicle's own ACL (the proxy's CN only) drops what it sends."""
    port = runner.free_port()
    ep = f"tls/127.0.0.1:{port}"
    z = load_config(None, [f"zenoh.tls_dir={json.dumps(str(certs))}", "zenoh.acl=true"]
                    ).zenoh.on_loopback(port)
    fake = ZenohConfig.for_role(z, "viewer", RUN, listen=(ep,), connect=())
    fake = dataclasses.replace(fake, mode="peer", access_control=None)
    sessions = [ZenohTransport(fake)]
    got = {"acl": [], "no_acl": []}
    have = threading.Event()
    try:
        for name, acl in (("acl", True), ("no_acl", False)):
            zc = ZenohConfig.for_role(dataclasses.replace(z, acl=acl), "vehicle", RUN)
            t = ZenohTransport(zc)
            sessions.append(t)
            t.subscribe(keys.stream(RUN, keys.UP, keys.RX),
                        lambda k, p, n=name: (got[n].append(p), n == "no_acl" and have.set()))
        deadline = time.monotonic() + 10.0
        while len(got["no_acl"]) < 20 and time.monotonic() < deadline:
            sessions[0].publish(keys.stream(RUN, keys.UP, keys.RX, "ref"), b"forged")
            have.wait(0.02)
        assert len(got["no_acl"]) >= 20  # the impersonator's samples do go out
        assert got["acl"] == []
    finally:
        for t in reversed(sessions):
            t.close()
