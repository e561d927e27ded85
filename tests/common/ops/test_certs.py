"""Mutual TLS + access control (deploy/tls/*.json5): only the control host's certificate moves the robot.

Real Zenoh sessions on loopback with the shipped profiles and certificates made by common.ops.certs. The
robot side runs the robot profile and counts what reaches its control/cmd subscriber. Attackers run
WITHOUT access control of their own (they control their config): what stops them must be the robot.
"""

from __future__ import annotations

import json
import time

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from common.ops.certs import ROLES, create_certs, tls_profile  # noqa: E402
from common.wire.keys import Keys  # noqa: E402
from common.wire.session import build_config, free_tcp_port  # noqa: E402

KEYS = Keys("fr3")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    base = tmp_path_factory.mktemp("pki")
    certs = create_certs(base / "certs", extra_roles=["intruder"])
    rogue = create_certs(base / "rogue", roles=("control",))  # a different CA issuing a "control" name
    return base, certs, rogue


@pytest.fixture(scope="module")
def robot(pki):
    base, certs, _ = pki
    port = free_tcp_port()
    profile = tls_profile("robot", certs.directory, base / "robot.json5")
    session = zenoh.open(build_config(None, (), [f"tls/127.0.0.1:{port}"], str(profile)))
    received: list[bytes] = []
    sub = session.declare_subscriber(KEYS.control_cmd, lambda s: received.append(s.payload.to_bytes()))
    yield session, port, received
    sub.undeclare()
    session.close()


def _attacker_conf(base, cert_dir, cert_role: str, port: int, acl: bool):
    profile = tls_profile("control", cert_dir, base / f"as-{cert_role}-{cert_dir.name}.json5", cert_role)
    conf = build_config(None, [f"tls/localhost:{port}"], (), str(profile))
    conf.insert_json5("listen/endpoints", "[]")  # only connect: never bind the profile's fixed port in tests
    if not acl:
        conf.insert_json5("access_control/enabled", "false")
    return conf


def _send_commands(conf, name: str, received: list, wait_link_s: float = 1.5) -> tuple[int, int]:
    """Open a session, publish 5 commands; returns (links to the robot, commands the robot got)."""
    before = len(received)
    with zenoh.open(conf) as session:
        deadline = time.monotonic() + wait_link_s
        while not session.info.links() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # let the robot's subscriber declaration arrive
        links = len(session.info.links())
        pub = session.declare_publisher(KEYS.control_cmd)
        for i in range(5):
            pub.put(json.dumps({"from": name, "i": i}).encode())
            time.sleep(0.02)
        time.sleep(0.4)
    return links, len(received) - before


def test_certs_have_role_names_and_chain_to_the_ca(pki):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    _, certs, _ = pki
    ca = x509.load_pem_x509_certificate(certs.ca_cert.read_bytes())
    for role in ROLES:
        cert = x509.load_pem_x509_certificate(certs.roles[role].cert.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"sightline-{role}"
        cert.verify_directly_issued_by(ca)
        assert (certs.roles[role].key.stat().st_mode & 0o077) == 0  # private keys not world-readable


def test_profiles_share_one_access_control_table():
    from common.ops.certs import DEPLOY_TLS_DIR

    tables = {
        r: json.loads(zenoh.Config.from_file(str(DEPLOY_TLS_DIR / f"{r}.json5")).get_json("access_control"))
        for r in ROLES
    }
    assert all(t == tables["robot"] for t in tables.values())
    assert tables["robot"]["enabled"] is True and tables["robot"]["default_permission"] == "deny"


@pytest.mark.parametrize(
    ("issuer", "role", "own_acl", "links", "got"),
    [
        # the control certificate moves the robot
        pytest.param("ours", "control", True, 1, 5, id="control-moves-the-robot"),
        # authenticated: TLS accepts it; the robot's access control drops its commands
        pytest.param("ours", "edge", False, 1, 0, id="edge-cannot-command-even-without-its-own-acl"),
        # a valid certificate whose name is no role gets nothing
        pytest.param("ours", "intruder", False, 1, 0, id="unknown-name-gets-nothing"),
        # a certificate from another CA cannot even connect
        pytest.param("rogue", "control", False, 0, 0, id="another-ca-cannot-connect"),
    ],
)
def test_who_can_command_the_robot(pki, robot, issuer, role, own_acl, links, got):
    base, certs, rogue = pki
    _, port, received = robot
    directory = (certs if issuer == "ours" else rogue).directory
    conf = _attacker_conf(base, directory, role, port, acl=own_acl)
    assert _send_commands(conf, f"{issuer}-{role}", received) == (links, got)


def test_peer_without_certificate_cannot_connect(pki, robot):
    base, certs, _ = pki
    _, port, received = robot
    # TLS with the CA (so it trusts the robot) but no client certificate of its own
    conf = build_config("peer", [f"tls/localhost:{port}"], ())
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs.ca_cert)))
    links, got = _send_commands(conf, "anonymous", received)
    assert links == 0 and got == 0
    # plain TCP to the TLS port
    links, got = _send_commands(build_config("peer", [f"tcp/127.0.0.1:{port}"], ()), "plain", received)
    assert links == 0 and got == 0


def test_robot_data_still_flows_to_the_control_host(pki, robot):
    base, certs, _ = pki
    session, port, _ = robot
    states: list[bytes] = []
    with zenoh.open(_attacker_conf(base, certs.directory, "control", port, acl=True)) as control:
        control.declare_subscriber(KEYS.robot_state, lambda s: states.append(s.payload.to_bytes()))
        time.sleep(0.8)
        for _ in range(5):
            session.put(KEYS.robot_state, b"state")
            time.sleep(0.02)
        time.sleep(0.3)
    assert len(states) == 5


def _command(session_id: int, seq: int) -> bytes:
    from common.wire import protocol

    now = time.time_ns()
    return protocol.pack(
        {
            "session": session_id,
            "seq": seq,
            "stamp_ns": now,
            "frame_stamp_ns": now,
            "twist": [0.01, 0.0, 0.0, 0.0, 0.0, 0.0],
            "controller": "test",
            "flags": [],
        }
    )


@pytest.mark.slow
def test_the_robot_service_obeys_only_the_control_certificate(pki, tmp_path):
    """The real `sightline robot` with the TLS profile: its own counters show whose commands it took."""
    import subprocess
    import sys

    from common.wire import protocol

    base, certs, _ = pki
    port = free_tcp_port()
    profile = tls_profile("robot", certs.directory, tmp_path / "robot.json5")
    log = open(tmp_path / "robot.log", "wb")  # noqa: SIM115
    robot = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "common.app.cli",
            "robot",
            "--scenario",
            "three-static",
            "--clock",
            "realtime",
            "--start-wait",
            "0.2",
            "--duration",
            "60",
            "-c",
            str(profile),
            "-l",
            f"tls/127.0.0.1:{port}",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    counters: list[dict] = []
    try:
        with (
            zenoh.open(_attacker_conf(base, certs.directory, "control", port, acl=True)) as control,
            zenoh.open(_attacker_conf(base, certs.directory, "edge", port, acl=False)) as edge,
        ):
            control.declare_subscriber(
                KEYS.robot_state,
                lambda s: counters.append(dict(protocol.unpack(s.payload.to_bytes()).get("counters") or {})),
            )
            deadline = time.monotonic() + 60
            while not counters and time.monotonic() < deadline and robot.poll() is None:
                time.sleep(0.1)
            assert counters, (tmp_path / "robot.log").read_text()[-2000:]
            for seq in range(1, 21):  # the edge's certificate, valid commands, no ACL of its own
                edge.put(KEYS.control_cmd, _command(777, seq))
                time.sleep(0.02)
            time.sleep(0.5)
            after_edge = dict(counters[-1])
            for seq in range(1, 21):  # the control host's certificate
                control.put(KEYS.control_cmd, _command(888, seq))
                time.sleep(0.02)
            time.sleep(0.5)
            after_control = dict(counters[-1])
    finally:
        robot.terminate()
        robot.wait(timeout=20)
        log.close()
    assert after_edge.get("accepted", 0) == 0
    assert not any(k.startswith("rejected_") and v for k, v in after_edge.items())  # never even reached it
    assert after_control.get("accepted", 0) >= 18
