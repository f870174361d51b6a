"""Trust on the bus: test certificates, mutual TLS and the generated access control on a loopback
endpoint, the double answers and double components the bus refuses, and the e-stop that always
stops. Certificates are made here (cryptography), never fetched."""
import json
import threading
import time
import tomllib

import pytest

from cell.core.config import BusConfig, TlsConfig, config_from_dict, load_config, require_secure
from cell.core.errors import Fault, UsageError
from cell.core.messages import ArmState, EStop, Instruction, LogMsg, SceneMsg, Status, TrajectoryMsg
from cell.core.scene import make_scene
from cell.runtime.bus import Bus, zenoh_config
from cell.runtime.bus_security import COMPONENTS, acl_config, acl_toml, common_name, main, make_test_pki

pytest.importorskip("cryptography")

ACL = acl_config("cell0")
TRAJ = TrajectoryMsg(t=[0.0, 0.5], q=[[0.0] * 7, [0.2] * 7], rate=100.0)
INS = Instruction(block_id=1, index=1, y=0.6, z=0.27, theta=0.0)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    cell = make_test_pki(d / "cell", [common_name("cell0", c) for c in (*COMPONENTS, "build")])
    stranger = make_test_pki(d / "stranger", ["cell0-controller"])     # the right name, another CA
    return cell, stranger


def _tls(pki, name, mtls=True):
    cell, _ = pki
    cert, key = cell[common_name("cell0", name)]
    return TlsConfig(root_ca=cell["ca"], cert=cert, key=key, mtls=mtls)


def _hub(pki, name="controller"):
    """The honest side: listens on a loopback mTLS endpoint under the cell's policy."""
    return Bus.open(listen=["tls/127.0.0.1:0"], adminspace=True, tls=_tls(pki, name), access_control=ACL)


def _join(hub, tls, acl=None):
    """A peer on the hub's endpoint; its own policy is its business (an intruder has none)."""
    return Bus.open(listen=[], connect=hub.locators(), tls=tls, access_control=acl or {})


def _until(pred, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _retry_request(bus, suffix, msg, wait=3.0, timeout=2.0):
    """Declarations travel asynchronously: ask again while nothing is known to serve the key."""
    end = time.monotonic() + wait
    while True:
        try:
            return bus.request(suffix, msg, timeout=timeout)
        except Fault as e:
            if "no component serves" not in str(e) or time.monotonic() > end:
                raise
            time.sleep(0.05)


# -- the policy and the config -------------------------------------------------------------------
def _allowed(acl, name, flow, message):
    """The key expressions subject `name` is allowed for (flow, message)."""
    pol = next(p for p in acl["policies"] if p["subjects"] == [name])
    rules = [r for r in acl["rules"] if r["id"] in pol["rules"]]
    return {k for r in rules if flow in r["flows"] and message in r["messages"] for k in r["key_exprs"]}


def test_the_generated_acl_denies_by_default_and_allows_each_component_its_own_keys():
    assert ACL["enabled"] is True and ACL["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in ACL["rules"])
    assert {s["id"]: s["cert_common_names"] for s in ACL["subjects"]}["designer"] == ["cell0-designer"]
    k = lambda *s: {f"cell/cell0/{x}" for x in s}
    serve = {c: _allowed(ACL, c, "ingress", "reply") for c in COMPONENTS}
    assert serve["designer"] == k("rpc/design") and serve["planner"] == k("rpc/plan", "rpc/plan_view")
    assert serve["twin"] == k("rpc/execute", "rpc/dry_run", "rpc/scan", "rpc/capture") and serve["camera"] == k("rpc/capture")
    assert serve["controller"] == set() and serve["recorder"] == set()
    assert _allowed(ACL, "controller", "ingress", "query") == k("rpc/scan", "rpc/capture", "rpc/plan",
                                                                "rpc/plan_view", "rpc/design", "rpc/execute",
                                                                "rpc/dry_run")
    assert all(not _allowed(ACL, c, "ingress", "query") for c in COMPONENTS if c != "controller")
    puts = {c: _allowed(ACL, c, "ingress", "put") for c in COMPONENTS}
    assert [c for c in COMPONENTS if "cell/cell0/estop" in puts[c]] == ["controller"]
    assert [c for c in COMPONENTS if "cell/cell0/arm/state" in puts[c]] == ["twin"]
    assert puts["recorder"] == set()
    assert _allowed(ACL, "planner", "ingress", "liveliness_token") == k("alive/planner")
    assert _allowed(ACL, "recorder", "ingress", "declare_subscriber") == k("**")
    # one process hosting several roles under one certificate gets their union
    build = acl_config("cell7", {"build": ["controller", "designer", "planner", "twin"], "camera": ["camera"]})
    assert {s["cert_common_names"][0] for s in build["subjects"]} == {"cell7-build", "cell7-camera"}
    assert "cell/cell7/arm/state" in _allowed(build, "build", "ingress", "put")
    with pytest.raises(UsageError, match="unknown role arm"):
        acl_config("cell0", {"x": ["arm"]})
    zenoh_config(BusConfig(access_control=ACL))          # zenoh 1.x takes it as it is


def test_a_cell_config_with_tls_and_the_generated_acl_opens_an_mtls_bus(pki, tmp_path):
    cell, _ = pki
    cert, key = cell["cell0-twin"]
    text = (f'[bus]\nlisten = ["tls/127.0.0.1:0"]\nadminspace = true\n\n'
            f'[bus.tls]\nroot_ca = "{cell["ca"]}"\ncert = "{cert}"\nkey = "{key}"\nmtls = true\n\n'
            + acl_toml(ACL))
    (tmp_path / "cell.toml").write_text(text)
    cfg = load_config(tmp_path / "cell.toml")
    assert cfg.bus.access_control == ACL and cfg.bus.tls.mtls
    zc = zenoh_config(cfg.bus)
    get = lambda k: json.loads(zc.get_json(f"transport/link/tls/{k}"))
    assert get("enable_mtls") is True and get("root_ca_certificate") == cell["ca"]
    assert get("listen_certificate") == get("connect_certificate") == cert
    assert get("listen_private_key") == get("connect_private_key") == key
    with Bus.open(cfg) as twin:
        twin.serve("rpc/execute", lambda traj: Status(stage="executed"))
        with _join(twin, _tls(pki, "controller"), ACL) as ctl:
            assert _retry_request(ctl, "rpc/execute", TRAJ).stage == "executed"
    with pytest.raises(UsageError, match="bus.tls.mtls: needs root_ca"):
        config_from_dict({"bus": {"tls": {"mtls": True}}})
    with pytest.raises(UsageError, match=r"bus.tls: tls/127.0.0.1:0 needs root_ca"):
        config_from_dict({"bus": {"listen": ["tls/127.0.0.1:0"]}})


# -- who gets in -----------------------------------------------------------------------------------
@pytest.mark.parametrize("who", ["no client certificate", "another CA's certificate"])
def test_a_peer_without_the_cells_certificate_gets_no_answer_from_rpc_execute(pki, who):
    cell, stranger = pki
    if who == "no client certificate":
        tls = TlsConfig(root_ca=cell["ca"])              # trusts the cell, shows nothing
    else:
        cert, key = stranger["cell0-controller"]         # the controller's name, signed by a stranger
        tls = TlsConfig(root_ca=cell["ca"], cert=cert, key=key)
    calls = []
    with _hub(pki, "twin") as twin:
        twin.serve("rpc/execute", lambda traj: (calls.append(traj), Status(stage="executed"))[1])
        with _join(twin, _tls(pki, "controller"), ACL) as ctl:      # the setup works for the cell's own
            assert _retry_request(ctl, "rpc/execute", TRAJ).stage == "executed"
        calls.clear()
        with _join(twin, tls) as intruder:
            assert intruder.session.info.peers_zid() == []           # the TLS handshake failed
            time.sleep(0.3)
            with pytest.raises(Fault, match="no component serves|no reply"):
                intruder.request("rpc/execute", TRAJ, timeout=1.0)
    assert calls == []


def test_a_valid_certificate_with_another_identity_is_denied_on_every_key_not_its_own(pki):
    """The designer's certificate, used by anything but the designer's own keys: its queryables
    on others' keys are never asked, its puts on others' keys never arrive, its tokens on others'
    names never appear, its queries and subscriptions on others' keys reach nothing."""
    heard, twin_calls = [], []
    with _hub(pki, "controller") as ctl, _join(ctl, _tls(pki, "designer")) as intruder:
        ctl.subscribe("**", lambda data, k: heard.append(ctl.suffix(k)), raw=True)
        # it serves its own rpc/design (answered) and others' keys (never asked)
        intruder.serve("rpc/design", lambda scene: INS)
        for k in ("rpc/execute", "rpc/plan", "rpc/scan"):
            intruder.serve(k, lambda m: Status(stage="forged"))
        assert _retry_request(ctl, "rpc/design", Status(stage="design")) == INS
        for k in ("rpc/execute", "rpc/plan", "rpc/scan"):
            with pytest.raises(Fault, match="no component serves"):
                ctl.request(k, TRAJ, timeout=1.0)
        # it publishes its own log (heard) and others' keys (dropped at the door)
        assert intruder.wait_matching("log")
        for k, m in [("arm/state", ArmState(t=0.0, q=[0.0] * 7)), ("estop", EStop(reason="forged")),
                     ("status", Status(stage="forged")), ("trajectory", TRAJ), ("instruction", INS),
                     ("scene", SceneMsg.of(make_scene([0.2, 0.14], 0.25)))]:
            intruder.publish(k, m)
        intruder.publish("log", LogMsg(level="info", text="mine", source="designer"))
        assert _until(lambda: "log" in heard)
        time.sleep(0.2)
        assert heard == ["log"]
        # tokens: its own name appears, another's does not
        intruder.session.liveliness().declare_token("cell/cell0/alive/twin")
        intruder.declare_alive("designer")
        assert _until(lambda: "designer" in ctl.alive())
        assert ctl.alive() == {"designer"}
    # what it asks and hears of the cell's keys (a fresh session: none of its own queryables)
    with _hub(pki, "twin") as twin, _join(twin, _tls(pki, "designer")) as asker:
        twin.serve("rpc/execute", lambda traj: (twin_calls.append(traj), Status(stage="executed"))[1])
        twin.serve("rpc/scan", lambda _: (twin_calls.append(_), Status(stage="scanned"))[1])
        got = []
        for k in ("estop", "arm/state", "camera/frames", "status"):
            asker.subscribe(k, lambda m, key: got.append((asker.suffix(key), m)))
        time.sleep(0.3)
        for k in ("rpc/execute", "rpc/scan"):
            with pytest.raises(Fault, match="no component serves"):
                asker.request(k, TRAJ, timeout=1.0)
        for k, m in [("arm/state", ArmState(t=0.0, q=[0.0] * 7)), ("status", Status(stage="scan")),
                     ("estop", EStop(reason="stop"))]:
            twin.publish(k, m)
        assert _until(lambda: got)
        time.sleep(0.2)
        assert got == [("estop", EStop(reason="stop"))]
    assert twin_calls == []


def test_the_generated_acl_lets_the_cells_own_components_work(pki):
    """The positive side: each component, under its own certificate, does all it does in a build.
    The hub is a build's process: the controller and a recorder in one session, one certificate
    whose policy entry is both roles'; the others join it (peers do not route for each other)."""
    names = {"build": ["controller", "recorder"], **{c: [c] for c in ("twin", "planner", "designer", "recorder")}}
    acl = acl_config("cell0", names)
    scene = SceneMsg.of(make_scene([0.2, 0.14], 0.25), stage="scan")
    join = lambda name: Bus.open(listen=[], connect=hub.locators(), tls=_tls(pki, name), access_control=acl)
    with Bus.open(listen=["tls/127.0.0.1:0"], adminspace=True, tls=_tls(pki, "build"), access_control=acl) as hub, \
            join("twin") as twin, join("planner") as planner, join("designer") as designer, \
            join("recorder") as recorder:
        alive, states, scenes, recorded, spoke = set(), [], [], [], []
        hub.watch_alive(lambda c, up: alive.add(c) if up else alive.discard(c))
        hub.subscribe("**", lambda data, k: recorded.append(hub.suffix(k)), raw=True)
        planner.subscribe("scene", lambda m, k: scenes.append(m))
        twin.subscribe("estop", lambda m, k: states.append(m))
        recorder.subscribe("**", lambda data, k: spoke.append(recorder.suffix(k)), raw=True)
        twin.serve("rpc/execute", lambda traj: Status(stage="executed"))
        planner.serve("rpc/plan", lambda ins: TRAJ)
        designer.serve("rpc/design", lambda m: INS)
        for bus, name in ((twin, "twin"), (planner, "planner"), (designer, "designer")):
            bus.declare_alive(name)
        assert _until(lambda: alive == {"twin", "planner", "designer"})
        assert _retry_request(hub, "rpc/execute", TRAJ).stage == "executed"
        assert _retry_request(hub, "rpc/plan", INS) == TRAJ
        assert _retry_request(hub, "rpc/design", scene) == INS
        assert twin.wait_matching("arm/state") and designer.wait_matching("log")
        assert hub.wait_matching("scene") and hub.wait_matching("estop")
        twin.publish("arm/state", ArmState(t=0.0, q=[0.0] * 7))
        designer.publish("log", LogMsg(level="info", text="re-design", source="designer"))
        hub.publish("scene", scene)
        hub.publish("status", Status(stage="scan"))
        hub.publish("estop", EStop(reason="test"))
        assert _until(lambda: {"arm/state", "log", "scene", "status", "estop"} <= set(recorded))
        assert _until(lambda: scenes and states and {"scene", "status", "estop"} <= set(spoke))
        with pytest.raises(Fault, match="'twin' is already alive"):
            hub.declare_alive("twin")             # the hub sees every spoke's token


# -- one of each -----------------------------------------------------------------------------------
def test_two_queryables_on_rpc_plan_make_the_request_a_fault():
    hub = Bus.open(listen=["tcp/127.0.0.1:0"], adminspace=True)
    try:
        one = Bus.open(listen=[], connect=hub.locators())
        two = Bus.open(listen=[], connect=hub.locators())
        try:
            one.serve("rpc/plan", lambda ins: TRAJ)
            assert _retry_request(hub, "rpc/plan", INS) == TRAJ
            t0 = time.monotonic()
            assert hub.request("rpc/plan", INS, timeout=3) == TRAJ
            assert time.monotonic() - t0 < 0.15          # one answer: no wait for a second
            two.declare_alive("planner")
            two.serve("rpc/plan", lambda ins: (time.sleep(0.05), TRAJ)[1])
            with pytest.raises(Fault, match=r"two components answer rpc/plan \(.*planner in zid "
                                            r".*\); the build refuses to go on") as e:
                assert _until(lambda: hub.request("rpc/plan", INS, timeout=3) is None, 3)
            print(f"\n{e.value}")
        finally:
            two.close()
            one.close()
        hub.serve("rpc/design", lambda scene: INS)
        hub.serve("rpc/design", lambda scene: INS)      # twice in one session is two as well
        with pytest.raises(Fault, match="two components answer rpc/design"):
            hub.request("rpc/design", Status(stage="x"), timeout=2)
    finally:
        hub.close()


def test_a_second_component_of_the_same_name_is_a_fault():
    a, b = Bus.pair()
    try:
        token = a.declare_alive("planner")
        with pytest.raises(Fault, match="a component 'planner' is already alive in cell cell0"):
            a.declare_alive("planner")                                   # the same session
        assert _until(lambda: "planner" in b.alive())
        with pytest.raises(Fault, match="'planner' is already alive.*the build refuses to go on"):
            b.declare_alive("planner")                                   # a connected peer
        b.declare_alive("designer")
        token.undeclare()
        assert _until(lambda: "planner" not in b.alive())
        b.declare_alive("planner")                                       # gone: it may come back
    finally:
        b.close()
        a.close()


# -- the e-stop --------------------------------------------------------------------------------------
def test_an_estop_stops_whatever_its_fields_say():
    from cell.runtime.controller import Controller
    a, b = Bus.pair()
    try:
        got, ev = [], threading.Event()
        b.subscribe("estop", lambda m, k: (got.append(m), ev.set()))
        ctl = Controller(b)
        assert a.wait_matching("estop")
        a.publish("estop", EStop(reason=""))
        assert ev.wait(3) and _until(lambda: ctl.estop)
        with pytest.raises(Fault, match="e-stop: e-stop \\(no reason given\\)"):
            ctl._check()
        for payload in (b'{"v":1,"kind":"estop","body":{}}', b"", Status(stage="x").encode()):
            ev.clear()
            a.session.put(a.key("estop"), payload)
            assert ev.wait(3)
        assert [type(m) for m in got] == [EStop] * 4 and all(m.reason.strip() for m in got)
        assert "undecodable" in got[1].reason and "'status' message" in got[3].reason
        assert b.dropped == 0
    finally:
        b.close()
        a.close()


# -- the build's rule ----------------------------------------------------------------------------------
def test_require_secure_refuses_a_wide_bus_with_a_real_arm_unless_mtls_and_acl(pki):
    cell, _ = pki
    cert, key = cell["cell0-controller"]
    wide = config_from_dict({"bus": {"listen": ["tcp/0.0.0.0:7447"]}})
    require_secure(wide, real_arm=False)                      # the twin: anything goes
    require_secure(config_from_dict({}), real_arm=True)       # loopback only
    require_secure(config_from_dict({"bus": {"listen": ["tcp/[::1]:0", "tcp/localhost:7447"]}}), real_arm=True)
    with pytest.raises(UsageError) as e:
        require_secure(wide, real_arm=True)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("bus: tcp/0.0.0.0:7447 reaches beyond loopback")
    assert "mtls = true" in msg and "tls/ endpoints only" in msg and "[bus.access_control]" in msg
    tls = {"root_ca": cell["ca"], "cert": cert, "key": key, "mtls": True}
    secure = {"listen": ["tls/192.168.1.10:7447"], "tls": tls, "access_control": ACL}
    require_secure(config_from_dict({"bus": secure}), real_arm=True)
    with pytest.raises(UsageError, match=r"needs \[bus.access_control\]") as e:
        require_secure(config_from_dict({"bus": {**secure, "access_control": {}}}), real_arm=True)
    assert "mtls" not in str(e.value)
    with pytest.raises(UsageError, match="needs .*mtls = true"):
        require_secure(config_from_dict({"bus": {**secure, "tls": {**tls, "mtls": False}}}), real_arm=True)
    with pytest.raises(UsageError, match="multicast scouting reaches beyond loopback"):
        require_secure(config_from_dict({"bus": {"multicast_scouting": True}}), real_arm=True)


def test_the_command_line_makes_certificates_and_prints_the_acl(tmp_path, capsys):
    assert main(["make-pki", str(tmp_path / "certs"), "cell0-controller", "cell0-camera"]) == 0
    names = sorted(p.name for p in (tmp_path / "certs").iterdir())
    assert names == ["ca-key.pem", "ca.pem", "cell0-camera-key.pem", "cell0-camera.pem",
                     "cell0-controller-key.pem", "cell0-controller.pem"]
    assert (tmp_path / "certs" / "cell0-camera-key.pem").stat().st_mode & 0o077 == 0
    capsys.readouterr()
    assert main(["acl", "--cell", "cell1", "build=controller+designer+planner+twin", "camera"]) == 0
    acl = tomllib.loads(capsys.readouterr().out)["bus"]["access_control"]
    assert acl == acl_config("cell1", {"build": ["controller", "designer", "planner", "twin"], "camera": ["camera"]})
    assert main(["acl", "x=arm"]) == 2


def test_require_secure_reads_the_bus_as_opened_flags_included():
    with Bus.open(listen=["tcp/127.0.0.1:0"]) as bus:
        require_secure(bus.bus_config, real_arm=True)
    wide = BusConfig(listen=["tcp/0.0.0.0:0"])
    with pytest.raises(UsageError, match="tcp/0.0.0.0:0 reaches beyond loopback"):
        require_secure(wide, real_arm=True)


def test_the_bus_flags_carry_the_certificates(pki):
    import argparse

    from cell.cli.common import add_bus_args, bus_from_args
    cell, _ = pki
    cert, key = cell["cell0-twin"]
    p = argparse.ArgumentParser()
    add_bus_args(p)
    args = p.parse_args(["--listen", "tls/127.0.0.1:0", "--tls-ca", cell["ca"], "--tls-cert", cert,
                         "--tls-key", key, "--mtls"])
    with bus_from_args(args) as bus:
        assert bus.bus_config.tls == TlsConfig(root_ca=cell["ca"], cert=cert, key=key, mtls=True)
    with pytest.raises(UsageError, match="set all three"):
        bus_from_args(p.parse_args(["--tls-ca", cell["ca"]]))
    with bus_from_args(p.parse_args([])) as bus:
        assert bus.bus_config.tls == TlsConfig()
