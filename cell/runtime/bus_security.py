"""Trust on the bus: who may say what, as a zenoh access-control policy, and test certificates.

    acl = acl_config("cell0")                       # every standalone component, deny by default
    acl = acl_config("cell0", {"controller": ["controller", "designer", "planner", "twin"],
                               "camera": ["camera"]})   # `cell build` hosting four roles in one process
    paths = make_test_pki("certs", ["cell0-controller", "cell0-camera"])
    require_secure(config, real_arm=True)            # UsageError unless mTLS and the ACL are on

Identity is the TLS certificate's common name, `<cell_id>-<name>` (e.g. "cell0-designer"),
checked by zenoh on every mTLS link. A session applies the policy to what each remote peer
sends it (ingress) and what it sends that peer (egress); a peer whose name is not in the
policy, or who has no certificate from the cell's CA, can do nothing. Within one process all
components share one session and one name: its policy entry is the union of their roles.

Command line (docs/bus-security.md):

    python -m cell.runtime.bus_security make-pki DIR NAME...   # CA + one cert/key per name
    python -m cell.runtime.bus_security acl [--cell ID] [NAME[=ROLE+ROLE]...]   # TOML for [bus.access_control]
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from cell.core.config import require_secure  # noqa: F401  (re-exported: the rule goes with the policy)
from cell.core.errors import UsageError
from cell.core.messages import (
    ARM_STATE,
    ESTOP,
    FRAMES,
    INSTRUCTION,
    LOG,
    RPC_CAPTURE,
    RPC_DESIGN,
    RPC_PLAN,
    RPC_PLAN_VIEW,
    SCENE,
    STATUS,
    TRAJECTORY,
    VERDICT,
)
from cell.runtime.rpc import RPC_DRY_RUN, RPC_EXECUTE, RPC_SCAN

RPCS = (RPC_SCAN, RPC_CAPTURE, RPC_PLAN, RPC_PLAN_VIEW, RPC_DESIGN, RPC_EXECUTE, RPC_DRY_RUN)


@dataclass(frozen=True)
class Role:
    """What one component does on the bus (key suffixes under cell/<id>/)."""
    serves: tuple = ()          # queryables it declares and answers
    publishes: tuple = ()
    subscribes: tuple = ()
    queries: tuple = ()
    alive: bool = True          # declares the liveliness token alive/<role>


# Every role may hear the e-stop: hearing one never harms, missing one might.
ROLES = {
    "controller": Role(publishes=(ESTOP, STATUS, SCENE, VERDICT, LOG, INSTRUCTION, TRAJECTORY),
                       subscribes=(ESTOP,), queries=RPCS),
    "designer": Role(serves=(RPC_DESIGN,), publishes=(LOG,), subscribes=(ESTOP,)),
    "planner": Role(serves=(RPC_PLAN, RPC_PLAN_VIEW), publishes=(LOG,), subscribes=(SCENE, ESTOP)),
    # `cell serve twin` also runs the twin's hand camera (rpc/capture, camera/frames)
    "twin": Role(serves=(RPC_EXECUTE, RPC_DRY_RUN, RPC_SCAN, RPC_CAPTURE), publishes=(ARM_STATE, FRAMES, LOG),
                 subscribes=(ESTOP, SCENE)),
    "camera": Role(serves=(RPC_CAPTURE,), publishes=(FRAMES, LOG), subscribes=(ESTOP,)),
    "recorder": Role(subscribes=("**",), alive=False),
}
COMPONENTS = tuple(ROLES)
_LIVELINESS_WATCH = ("declare_liveliness_subscriber", "liveliness_query")


def common_name(cell_id: str, name: str) -> str:
    """The certificate common name of component `name` in cell `cell_id`."""
    return f"{cell_id}-{name}"


def _roles_of(components) -> dict:
    """{name: [role, ...]} from an iterable of role names or a mapping name -> roles."""
    if components is None:
        components = COMPONENTS
    items = components.items() if isinstance(components, dict) else ((c, [c]) for c in components)
    out = {}
    for name, roles in items:
        roles = [roles] if isinstance(roles, str) else list(roles)
        bad = [r for r in roles if r not in ROLES]
        if bad or not roles:
            raise UsageError(f"acl: {name}: unknown role {bad[0] if bad else '(none)'} "
                             f"(known: {', '.join(COMPONENTS)})")
        out[name] = roles
    return out


def _rules_for(cell_id: str, name: str, roles: list) -> list:
    """The allow rules of one certificate name: (id, flow, messages, key suffixes) per group."""
    def union(attr):
        return sorted({k for r in roles for k in getattr(ROLES[r], attr)})
    serves, publishes, subscribes, queries = (union(a) for a in ("serves", "publishes", "subscribes", "queries"))
    tokens = sorted(f"alive/{r}" for r in roles if ROLES[r].alive)
    groups = [
        # what the peer may send us
        ("ingress", ["declare_queryable", "reply"], serves),
        ("ingress", ["put"], publishes),
        ("ingress", ["declare_subscriber"], subscribes),
        ("ingress", ["query"], queries),
        ("ingress", ["liveliness_token"], tokens),
        ("ingress", list(_LIVELINESS_WATCH), ["alive/**"]),
        # what we may send the peer: data only where it is a party; our declarations freely
        # (they say what we serve or hear, and the peer cannot use a key its ingress denies)
        ("egress", ["put"], subscribes),
        ("egress", ["query"], serves),
        ("egress", ["reply"], queries),
        ("egress", ["declare_subscriber", "declare_queryable"], ["**"]),
        ("egress", ["liveliness_token", *_LIVELINESS_WATCH], ["alive/**"]),
    ]
    rules = []
    for flow, messages, suffixes in groups:
        if suffixes:
            rules.append({"id": f"{name}-{flow}-{'-'.join(messages)}", "permission": "allow", "flows": [flow],
                          "messages": messages, "key_exprs": [f"cell/{cell_id}/{s}" for s in suffixes]})
    return rules


def acl_config(cell_id: str = "cell0", components=None) -> dict:
    """A zenoh `access_control` table that denies everything by default and allows each component,
    known by its certificate common name `<cell_id>-<name>`, only its own keys. `components`:
    role names (default: all of COMPONENTS, one process each), or {name: [roles]} for a process
    that hosts several roles under one certificate."""
    rules, subjects, policies = [], [], []
    for name, roles in _roles_of(components).items():
        mine = _rules_for(cell_id, name, roles)
        rules += mine
        subjects.append({"id": name, "cert_common_names": [common_name(cell_id, name)]})
        policies.append({"id": f"{name}-policy", "rules": [r["id"] for r in mine], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_toml(acl: dict, table: str = "bus.access_control") -> str:
    """The ACL as TOML for a cell config (JSON strings and arrays of strings are valid TOML)."""
    lines = [f"[{table}]"]
    for k, v in acl.items():
        if not isinstance(v, list):
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in acl.items():
        if isinstance(v, list):
            for item in v:
                lines += ["", f"[[{table}.{k}]]"] + [f"{f} = {json.dumps(x)}" for f, x in item.items()]
    return "\n".join(lines) + "\n"


# -- test certificates ------------------------------------------------------------------------------
def make_test_pki(directory, names, hosts=("localhost", "127.0.0.1"), days: int = 30) -> dict:
    """A throw-away CA and one certificate + key per name (its common name), PEM, in `directory`:
    ca.pem, ca-key.pem, <name>.pem, <name>-key.pem. Each certificate serves and connects (both
    extended key usages) for `hosts` (DNS names or IP addresses). -> {"ca": path, name: (cert, key)}.
    For tests and a bench: a real cell keeps its CA key off the cell's machines."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(minutes=5)
    until = now + datetime.timedelta(days=days)

    def write_key(key, path):
        path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
        path.chmod(0o600)

    def subject(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = subject(f"{d.name or 'cell'} test CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    out = {"ca": str(d / "ca.pem")}
    (d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    write_key(ca_key, d / "ca-key.pem")
    alt = []
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(subject(name)).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                             content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        (d / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_key(key, d / f"{name}-key.pem")
        out[name] = (str(d / f"{name}.pem"), str(d / f"{name}-key.pem"))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cell.runtime.bus_security", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="verb", required=True)
    m = sub.add_parser("make-pki", help="a test CA and one certificate + key per name, PEM")
    m.add_argument("dir")
    m.add_argument("names", nargs="+", help="common names, e.g. cell0-controller cell0-camera")
    m.add_argument("--host", action="append", help="a DNS name or IP the certificates are valid for "
                   "(repeat; default localhost and 127.0.0.1)")
    m.add_argument("--days", type=int, default=30)
    a = sub.add_parser("acl", help="print the [bus.access_control] table (TOML) for a cell")
    a.add_argument("--cell", default="cell0")
    a.add_argument("names", nargs="*", help="NAME or NAME=ROLE+ROLE (a process hosting several roles); "
                   f"default: {' '.join(COMPONENTS)}")
    args = p.parse_args(argv)
    try:
        if args.verb == "make-pki":
            out = make_test_pki(args.dir, args.names, hosts=tuple(args.host or ("localhost", "127.0.0.1")),
                                days=args.days)
            for k, v in out.items():
                print(f"{k}: {v if isinstance(v, str) else ' '.join(v)}")
        else:
            comps = {n.split("=", 1)[0]: (n.split("=", 1)[1].split("+") if "=" in n else [n])
                     for n in args.names} or None
            print(acl_toml(acl_config(args.cell, comps)), end="")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
