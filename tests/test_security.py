"""The production router config (deploy/zenoh/router-secure.json5) on loopback, for real.

A throwaway CA and role certificates are made with trustme; the committed configs are loaded
with zenoh, only their certificate paths, endpoints and passwords substituted, and a router
process is started from the result. Router-level tests use plain Zenoh sessions on the bpicert
keys; the daemon-level tests run the real ``bpicert`` daemons against the same router.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import trustme
import zenoh

from bpicert.services.cluster import free_port
from bpicert.services.keys import Keys

ROOT = Path(__file__).resolve().parents[1]
ZDIR = ROOT / "deploy" / "zenoh"
ROLES = ("worker", "operator", "service", "dashboard", "router")
KEYS = Keys("sec")

pytestmark = [pytest.mark.zenoh]


# ---------------------------------------------------------------------------------------------
# PKI and config materialisation


@dataclass
class Pki:
    dir: Path
    passwords: dict[str, str]


def _issue(ca: Any, cn: str, out: Path, name: str) -> None:
    cert = ca.issue_cert("localhost", "127.0.0.1", common_name=cn)
    cert.private_key_pem.write_to_path(str(out / f"{name}.key"))
    cert.cert_chain_pems[0].write_to_path(str(out / f"{name}.pem"))


def make_pki(out: Path) -> Pki:
    """An /etc/bpicert-like tree: tls/ with a CA, one certificate per role (CN bpicert-<role>)
    and a rogue CA's worker certificate; zenoh-users.txt with fresh passwords."""
    (out / "tls").mkdir(parents=True, exist_ok=True)
    ca = trustme.CA()
    ca.cert_pem.write_to_path(str(out / "tls" / "ca.pem"))
    for role in ROLES:
        _issue(ca, f"bpicert-{role}", out / "tls", role)
    _issue(trustme.CA(), "bpicert-worker", out / "tls", "rogue-worker")
    passwords = {role: f"{role}-{os.urandom(6).hex()}" for role in ROLES}
    (out / "zenoh-users.txt").write_text("".join(f"{r}:{p}\n" for r, p in passwords.items()))
    return Pki(out, passwords)


def committed(name: str, zdir: Path = ZDIR) -> dict[str, Any]:
    """The committed config as zenoh parsed it (every key, defaults filled in)."""
    return json.loads(str(zenoh.Config.from_file(str(zdir / name))))


# values zenoh may hold either as a list or as a per-mode dict: compared whole
_LEAVES = {"listen/endpoints", "connect/endpoints"}


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict) and prefix not in _LEAVES:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}/{k}" if prefix else k))
        return out
    return {prefix: d}


def _set(d: dict[str, Any], path: str, value: Any) -> None:
    *parents, last = path.split("/")
    for p in parents:
        d = d[p]
    d[last] = value


TLS_PATHS = [
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
]


def materialize(
    name: str,
    pki: Pki,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    password: str | None = None,
    edits: dict[str, Any] | None = None,
    zdir: Path = ZDIR,
) -> tuple[dict[str, Any], set[str]]:
    """Load ``name``, point it at ``pki`` and loopback; return the config and the keys changed."""
    conf = committed(name, zdir)
    flat = flatten(conf)
    changed: set[str] = set()
    for path in [*TLS_PATHS, "transport/auth/usrpwd/dictionary_file"]:
        value = flat.get(path)
        if isinstance(value, str):
            # /etc/bpicert/X as deployed -> the test's tree
            assert value.startswith("/etc/bpicert/"), (name, path, value)
            _set(conf, path, str(pki.dir / value.removeprefix("/etc/bpicert/")))
            changed.add(path)
    user = flat.get("transport/auth/usrpwd/user")
    if isinstance(user, str):
        _set(conf, "transport/auth/usrpwd/password", password or pki.passwords[user])
        changed.add("transport/auth/usrpwd/password")
    if listen is not None:
        _set(conf, "listen/endpoints", listen)
        changed.add("listen/endpoints")
    if connect is not None:
        _set(conf, "connect/endpoints", connect)
        changed.add("connect/endpoints")
    for path, value in (edits or {}).items():
        _set(conf, path, value)
        changed.add(path)
    return conf, changed


def write_config(conf: dict[str, Any], path: Path) -> Path:
    path.write_text(json.dumps(conf, indent=1))
    zenoh.Config.from_file(str(path))  # still a valid config after substitution
    return path


# ---------------------------------------------------------------------------------------------
# processes and sessions


def bpicert_exe() -> str:
    return str(Path(sys.executable).with_name("bpicert"))


def start_router(config: Path) -> subprocess.Popen[str]:
    """``bpicert router --config CONFIG``: the production router exactly as deployed."""
    cmd = [bpicert_exe(), "router", "--config", str(config)]
    with open(config.with_suffix(".log"), "w") as log:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen[str], timeout: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def open_client(conf: dict[str, Any], deadline: float = 20.0) -> Any:
    """Open a client session, retrying while the router is still starting."""
    t0 = time.monotonic()
    while True:
        try:
            return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        except zenoh.ZError:
            if time.monotonic() - t0 > deadline:
                raise
            time.sleep(0.1)


def refused(conf: dict[str, Any]) -> str:
    """Assert zenoh.open fails with this config; return the error text."""
    with pytest.raises(zenoh.ZError) as info:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        session.close()
    return str(info.value)


def get_until(
    session: Any, key: str, payload: bytes = b"{}", deadline: float = 10.0
) -> list[bytes]:
    """Query until a reply arrives (right after connect a get may see no queryable yet)."""
    t0 = time.monotonic()
    while True:
        replies = [
            r.ok.payload.to_bytes()
            for r in session.get(key, payload=payload, timeout=2.0)
            if r.ok is not None
        ]
        if replies or time.monotonic() - t0 > deadline:
            return replies
        time.sleep(0.1)


def get_once(session: Any, key: str, timeout: float = 1.5) -> list[bytes]:
    return [
        r.ok.payload.to_bytes()
        for r in session.get(key, payload=b"{}", timeout=timeout)
        if r.ok is not None
    ]


def denied(session: Any, key: str, fence: str, payload: bytes = b"{}") -> list[bytes]:
    """The replies to a query the ACL should drop, collected up to a fence, not a timeout.

    First the session's allowed query on ``fence`` is answered: the routes to the service
    exist, so silence afterwards is the ACL's doing, not a route not yet learnt. Then the
    query, then the fence again: the router handles one link's messages in order, the
    service answers in the order queries arrive, and replies come back on one link in
    order, so once the second fence is answered any reply the query was going to get has
    arrived (the query pends meanwhile; closing the session drops it).
    """
    assert get_until(session, fence) == [b"ok"], f"the fence {fence} was not answered"
    pending = session.get(key, payload=payload, timeout=60.0)
    assert get_until(session, fence) == [b"ok"], f"the fence {fence} was not answered"
    out = []
    while True:
        try:
            reply = pending.try_recv()
        except zenoh.ZError:  # finalized: empty and closed
            break
        if reply is None:
            break
        if reply.ok is not None:
            out.append(reply.ok.payload.to_bytes())
    return out


def wait_for(pred: Callable[[], bool], deadline: float = 10.0) -> bool:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > deadline:
            return False
        time.sleep(0.05)
    return True


@dataclass
class Secure:
    pki: Pki
    port: int
    router: subprocess.Popen[str]

    @property
    def endpoint(self) -> str:
        return f"tls/localhost:{self.port}"

    def client(self, role: str, **kw: Any) -> dict[str, Any]:
        conf, _ = materialize(f"client-{role}.json5", self.pki, connect=[self.endpoint], **kw)
        return conf

    def client_file(self, role: str, path: Path, **kw: Any) -> Path:
        return write_config(self.client(role, **kw), path)


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Secure]:
    tmp = tmp_path_factory.mktemp("secure")
    pki = make_pki(tmp / "pki")
    port = free_port()
    conf, _ = materialize("router-secure.json5", pki, listen=[f"tls/localhost:{port}"])
    router = start_router(write_config(conf, tmp / "router.json5"))
    env = Secure(pki, port, router)
    try:
        # the router is up once a valid client gets in
        open_client(env.client("service")).close()
        yield env
    finally:
        stop(router)


class Service:
    """A stand-in coordinator/aggregator on the service credentials: answers every queryable."""

    def __init__(self, conf: dict[str, Any], keys: Keys = KEYS) -> None:
        self.session = open_client(conf)
        self.seen: list[str] = []
        self.tokens: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._decl = [
            self.session.declare_queryable(k, self._answer)
            for k in (
                keys.submit,
                keys.cancel,
                keys.status,
                keys.lease,
                keys.renew,
                f"{keys.prefix}/coord/release",
                keys.done,
                keys.result,
            )
        ]
        self._decl.append(
            self.session.liveliness().declare_subscriber(keys.worker_token("**"), self._token)
        )

    def _answer(self, query: Any) -> None:
        with self._lock:
            self.seen.append(str(query.key_expr))
        query.reply(query.key_expr, b"ok")

    def _token(self, sample: Any) -> None:
        with self._lock:
            self.tokens.append((str(sample.key_expr), str(sample.kind)))

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()
        self.session.close()


@pytest.fixture
def service(secure: Secure) -> Iterator[Service]:
    svc = Service(secure.client("service"))
    try:
        yield svc
    finally:
        svc.close()


# ---------------------------------------------------------------------------------------------
# the committed files and their substitution


def test_substitution_changes_only_paths_endpoints_and_passwords(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki")
    for name in sorted(p.name for p in ZDIR.glob("*.json5")):
        original = flatten(committed(name))
        conf, changed = materialize(
            name, pki, listen=["tls/localhost:1"], connect=["tls/localhost:2"]
        )
        after = flatten(
            json.loads(str(zenoh.Config.from_file(str(write_config(conf, tmp_path / name)))))
        )
        differ = {k for k in original.keys() | after.keys() if original.get(k) != after.get(k)}
        assert differ <= changed, (name, differ - changed)
        allowed = {
            "listen/endpoints",
            "connect/endpoints",
            "transport/auth/usrpwd/password",
            "transport/auth/usrpwd/dictionary_file",
            *TLS_PATHS,
        }
        assert changed <= allowed, (name, changed - allowed)


def test_secure_configs_require_tls_mtls_and_credentials() -> None:
    for name in ("router-secure.json5", "router-site-a.json5", "router-site-b.json5"):
        flat = flatten(committed(name))
        assert flat["transport/link/protocols"] == ["tls"], name
        assert flat["transport/link/tls/enable_mtls"] is True, name
        assert flat["access_control/enabled"] is True, name
        assert flat["access_control/default_permission"] == "deny", name
        assert flat["transport/auth/usrpwd/dictionary_file"], name
    for role in ("worker", "operator", "service"):
        flat = flatten(committed(f"client-{role}.json5"))
        assert flat["mode"] == "client"
        assert flat["transport/link/tls/enable_mtls"] is True
        assert flat["transport/link/tls/connect_certificate"].endswith(f"/{role}.pem")
        assert flat["transport/auth/usrpwd/user"] == role
        assert flat["transport/auth/usrpwd/password"].startswith("CHANGE-ME"), "placeholder only"


def test_site_routers_share_the_production_acl_and_tls() -> None:
    base = committed("router-secure.json5")
    for name in ("router-site-a.json5", "router-site-b.json5"):
        site = committed(name)
        if name == "router-site-b.json5":
            # the one deliberate difference: the router it dialled never sent it a user name
            (router,) = [s for s in site["access_control"]["subjects"] if s["id"] == "router"]
            assert router["usernames"] is None and router["cert_common_names"] == ["bpicert-router"]
            router["usernames"] = ["router"]
        assert site["access_control"] == base["access_control"], name
        assert site["transport"]["link"] == base["transport"]["link"], name
    b = committed("router-site-b.json5")
    assert b["connect"]["endpoints"] and b["transport"]["auth"]["usrpwd"]["user"] == "router"


def _every_key(keys: Keys) -> dict[str, str]:
    """Every key expression ``Keys`` can produce: properties, and methods called with "x"."""
    import inspect

    out = {}
    for name, member in vars(Keys).items():
        if name.startswith("_"):
            continue
        if isinstance(member, property):
            value = getattr(keys, name)
        elif inspect.isfunction(member):
            n = len(inspect.signature(member).parameters) - 1
            value = member(keys, *["x"] * n)
        else:
            continue
        if isinstance(value, str) and value.startswith(keys.prefix + "/"):
            out[name] = value
    return out


def test_acl_covers_every_key_the_services_use() -> None:
    """Each key in services/keys.py is allowed to some role: a new key needs an ACL decision."""
    acl = committed("router-secure.json5")["access_control"]
    granted = {
        ke for rule in acl["rules"] if rule["id"] != "router-link" for ke in rule["key_exprs"]
    }
    used = _every_key(Keys("ns"))
    assert {"submit", "lease", "result", "events", "worker_token"} <= set(used)
    for name, key in used.items():
        assert any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key)) for ke in granted), (name, key)


# ---------------------------------------------------------------------------------------------
# the production router, router-level


@pytest.mark.slow
def test_roles_get_exactly_what_the_acl_grants(secure: Secure, service: Service) -> None:
    with (
        open_client(secure.client("worker")) as worker,
        open_client(secure.client("operator")) as op,
    ):
        # granted: worker leases, renews, sends results, holds a token; operator submits
        assert get_until(worker, KEYS.lease) == [b"ok"]
        assert get_once(worker, KEYS.renew) == [b"ok"]
        assert get_once(worker, KEYS.result) == [b"ok"]
        token = worker.liveliness().declare_token(KEYS.worker_token("w1"))
        assert wait_for(lambda: (KEYS.worker_token("w1"), "SampleKind.PUT") in service.tokens)
        assert get_until(op, KEYS.submit) == [b"ok"]
        assert get_once(op, KEYS.cancel) == [b"ok"]
        assert get_once(op, KEYS.status) == [b"ok"]
        events: list[bytes] = []
        sub = op.declare_subscriber(
            KEYS.events("**"), lambda s: events.append(s.payload.to_bytes())
        )

        def published() -> bool:
            service.session.put(KEYS.events("j1"), b"progress")
            return bool(events)

        assert wait_for(published)

        # refused: the worker submits, cancels, reads status, plays aggregator; nobody wildcards
        # (each denied query is fenced by an allowed one of the same session: see denied())
        before = len(service.seen)
        for key in (KEYS.submit, KEYS.cancel, KEYS.status, KEYS.done):
            assert denied(worker, key, fence=KEYS.lease) == [], key
        assert denied(worker, f"{KEYS.prefix}/**", fence=KEYS.lease) == []
        assert denied(op, f"{KEYS.prefix}/**", fence=KEYS.status) == []
        # the router's admin space (a session always answers for its own, so name the router)
        router_zid = str(op.info.routers_zid()[0])
        assert denied(op, f"@/{router_zid}/**", fence=KEYS.status) == []
        # the service saw the fences and nothing else
        assert Counter(service.seen[before:]) == {KEYS.lease: 10, KEYS.status: 4}, (
            "a denied query reached the service"
        )
        # a worker cannot subscribe to events nor publish them (its own session still delivers
        # its own put to its own subscriber, which is local and not what is checked)
        wevents: list[bytes] = []
        wsub = worker.declare_subscriber(
            KEYS.events("**"), lambda s: wevents.append(s.payload.to_bytes())
        )
        worker.put(KEYS.events("j1"), b"forged")
        # fences instead of a sleep: a router handles one link's messages in order, and one
        # link's messages arrive in order. The worker's allowed round trip means the router has
        # handled the forged put before the service publishes progress-2; progress-2 arriving at
        # the operator means anything routed to it before has arrived too; the worker's second
        # round trip is answered by the service after progress-2, so it arrives after it
        assert get_once(worker, KEYS.lease) == [b"ok"]
        service.session.put(KEYS.events("j2"), b"progress-2")
        assert wait_for(lambda: b"progress-2" in events)
        assert get_once(worker, KEYS.lease) == [b"ok"]
        assert b"progress-2" not in wevents and b"forged" not in events
        # the coordinator's wake-up reaches workers; a worker cannot forge one for the others
        wakes: list[bytes] = []
        wake_sub = op.declare_subscriber(KEYS.work, lambda s: wakes.append(s.payload.to_bytes()))
        worker_wakes: list[bytes] = []
        worker_wake_sub = worker.declare_subscriber(
            KEYS.work, lambda s: worker_wakes.append(s.payload.to_bytes())
        )

        def woken() -> bool:
            service.session.put(KEYS.work, b"wake")
            return b"wake" in wakes and b"wake" in worker_wakes

        assert wait_for(woken)
        worker.put(KEYS.work, b"forged-wake")
        assert get_once(worker, KEYS.lease) == [b"ok"]  # the router has handled the forged put
        service.session.put(KEYS.work, b"wake-2")
        assert wait_for(lambda: b"wake-2" in wakes)  # so a forwarded forgery would be here
        assert b"forged-wake" not in wakes
        token.undeclare()
        assert wait_for(lambda: (KEYS.worker_token("w1"), "SampleKind.DELETE") in service.tokens)
        sub.undeclare()
        wsub.undeclare()
        wake_sub.undeclare()
        worker_wake_sub.undeclare()


@pytest.mark.slow
def test_a_worker_cannot_impersonate_the_coordinator(secure: Secure, service: Service) -> None:
    with (
        open_client(secure.client("worker")) as rogue,
        open_client(secure.client("operator")) as op,
    ):
        seen: list[str] = []
        q = rogue.declare_queryable(
            KEYS.submit, lambda query: (seen.append("x"), query.reply(query.key_expr, b"fake"))
        )
        t = rogue.liveliness().declare_token(f"{KEYS.prefix}/alive/coordinator/fake")
        # the router handles the rogue's link in order: once its allowed lease round trip is
        # answered, the declarations before it have been accepted or refused (no sleep)
        assert get_until(rogue, KEYS.lease) == [b"ok"]
        # only the real service answers a submit; the rogue's queryable never sees it
        assert get_until(op, KEYS.submit) == [b"ok"] and seen == []
        with open_client(secure.client("service")) as svc:
            alive = [
                str(r.ok.key_expr)
                for r in svc.liveliness().get(f"{KEYS.prefix}/alive/**", timeout=1.5)
                if r.ok
            ]
        assert alive == []
        t.undeclare()
        q.undeclare()


def test_wrong_password_is_refused(secure: Secure, service: Service) -> None:
    refused(secure.client("worker", password="not-the-password"))
    # the right password of another role does not fit this certificate's user either
    refused(secure.client("worker", password=secure.pki.passwords["operator"]))
    assert service.seen == []


def test_missing_credentials_are_refused(secure: Secure, service: Service) -> None:
    refused(
        secure.client(
            "worker",
            edits={"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None},
        )
    )
    assert service.seen == []


def test_missing_client_certificate_is_refused(secure: Secure, service: Service) -> None:
    no_cert = {
        "transport/link/tls/enable_mtls": False,
        "transport/link/tls/connect_private_key": None,
        "transport/link/tls/connect_certificate": None,
    }
    refused(secure.client("worker", edits=no_cert))
    assert service.seen == []


def test_certificate_from_another_ca_is_refused(secure: Secure, service: Service) -> None:
    conf = secure.client("worker")
    tls = conf["transport"]["link"]["tls"]
    tls["connect_private_key"] = str(secure.pki.dir / "tls" / "rogue-worker.key")
    tls["connect_certificate"] = str(secure.pki.dir / "tls" / "rogue-worker.pem")
    refused(conf)


def test_plain_tcp_is_refused(secure: Secure) -> None:
    conf = json.loads(str(zenoh.Config.from_file(str(ZDIR / "client.json5"))))
    conf["connect"]["endpoints"] = [f"tcp/127.0.0.1:{secure.port}"]
    refused(conf)


def test_credentials_of_one_role_with_the_certificate_of_another_get_nothing(
    secure: Secure, service: Service
) -> None:
    # operator's user and password, worker's certificate: authenticated, but no subject matches
    conf = secure.client("operator")
    tls = conf["transport"]["link"]["tls"]
    tls["connect_private_key"] = str(secure.pki.dir / "tls" / "worker.key")
    tls["connect_certificate"] = str(secure.pki.dir / "tls" / "worker.pem")
    with open_client(conf) as mixed:
        # no key is this session's to fence with (every one is denied), so these two wait
        # out their timeout: the one negative check here that rests on a clock
        assert get_once(mixed, KEYS.submit) == [] and get_once(mixed, KEYS.lease) == []
    assert service.seen == []


@pytest.mark.slow
def test_two_sites_a_worker_at_site_b_reaches_the_coordinator_at_site_a(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki")
    port_a, port_b = free_port(), free_port()
    a, _ = materialize("router-site-a.json5", pki, listen=[f"tls/localhost:{port_a}"])
    b, _ = materialize(
        "router-site-b.json5",
        pki,
        listen=[f"tls/localhost:{port_b}"],
        connect=[f"tls/localhost:{port_a}"],
    )
    ra = start_router(write_config(a, tmp_path / "a.json5"))
    rb = start_router(write_config(b, tmp_path / "b.json5"))
    try:

        def client(role: str, port: int) -> dict[str, Any]:
            return materialize(f"client-{role}.json5", pki, connect=[f"tls/localhost:{port}"])[0]

        svc = Service(client("service", port_a))
        try:
            with open_client(client("worker", port_b)) as worker:
                assert get_until(worker, KEYS.lease, deadline=20.0) == [b"ok"]
                worker.liveliness().declare_token(KEYS.worker_token("wb"))
                assert wait_for(lambda: (KEYS.worker_token("wb"), "SampleKind.PUT") in svc.tokens)
                # site B's own ACL still applies to its clients
                assert denied(worker, KEYS.submit, fence=KEYS.lease) == []
                assert KEYS.submit not in svc.seen
        finally:
            svc.close()
    finally:
        stop(rb)
        stop(ra)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_the_provisioning_script_makes_a_working_tree(tmp_path: Path) -> None:
    """deploy/pki/provision.sh (openssl, no trustme): its tree runs the production router."""
    etc = tmp_path / "etc-bpicert"
    res = subprocess.run(
        ["bash", str(ROOT / "deploy" / "pki" / "provision.sh"), str(etc), "localhost", "127.0.0.1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    users = dict(line.split(":", 1) for line in (etc / "zenoh-users.txt").read_text().split())
    assert set(users) == set(ROLES) and len(set(users.values())) == len(ROLES)
    for role in ("worker", "operator", "service"):
        conf = committed(f"client-{role}.json5", etc / "zenoh")
        assert conf["transport"]["auth"]["usrpwd"]["password"] == users[role]
    assert not any("CHANGE-ME" in p.read_text() for p in (etc / "zenoh").glob("*.json5"))
    assert oct((etc / "tls" / "worker.key").stat().st_mode & 0o777) == "0o600"
    # a second run must not overwrite live credentials
    again = subprocess.run(
        ["bash", str(ROOT / "deploy" / "pki" / "provision.sh"), str(etc), "localhost"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert again.returncode == 2 and "refusing" in again.stderr

    pki = Pki(etc, users)
    port = free_port()
    ep = f"tls/localhost:{port}"
    router_conf, _ = materialize("router-secure.json5", pki, listen=[ep], zdir=etc / "zenoh")
    router = start_router(write_config(router_conf, tmp_path / "router.json5"))
    try:

        def client(role: str) -> dict[str, Any]:
            return materialize(f"client-{role}.json5", pki, connect=[ep], zdir=etc / "zenoh")[0]

        svc = Service(client("service"))
        try:
            with open_client(client("worker")) as worker:
                assert denied(worker, KEYS.submit, fence=KEYS.lease) == []  # lease: ok
            with open_client(client("operator")) as op:
                assert get_until(op, KEYS.submit) == [b"ok"]
        finally:
            svc.close()
    finally:
        stop(router)


# ---------------------------------------------------------------------------------------------
# the real daemons behind the production router (fixtures procs, compute_dir, job_spec come
# from tests/conftest.py; the compute target is the one conftest writes to compute_dir)

DAEMON_COMPUTE = "svc_test_compute:compute_unit"
SYSTEMD = ROOT / "deploy" / "systemd"


def unit_env(**overrides: str) -> dict[str, str]:
    """deploy/systemd/bpicert.env with the given values replaced."""
    env = {}
    for line in (SYSTEMD / "bpicert.env").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = value.strip()
    assert set(overrides) <= set(env), set(overrides) - set(env)
    return {**env, **overrides}


def unit_argv(unit: str, env: dict[str, str]) -> list[str]:
    """A unit's ExecStart, ${VAR}s expanded, without the executable: bpicert's argv."""
    import re
    import shlex

    (line,) = [
        ln for ln in (SYSTEMD / unit).read_text().splitlines() if ln.startswith("ExecStart=")
    ]
    argv = shlex.split(line.removeprefix("ExecStart="))
    assert argv[0].endswith("/bpicert"), argv
    return [re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], a) for a in argv[1:]]


def _ledger_jobs(state: Path) -> list[tuple[str, str]]:
    import sqlite3

    db = sqlite3.connect(f"file:{state / 'ledger.sqlite3'}?mode=ro", uri=True)
    try:
        return [tuple(r) for r in db.execute("SELECT job_id, state FROM jobs ORDER BY seq")]
    finally:
        db.close()


@pytest.mark.slow
def test_daemons_behind_the_secure_router_refuse_bad_clients_and_complete_a_job(
    procs: Any, job_spec: Path, tmp_path: Path
) -> None:
    """Router, coordinator, aggregator and worker started from the systemd units' ExecStart."""
    pki = make_pki(tmp_path / "pki")
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    conf, _ = materialize("router-secure.json5", pki, listen=[endpoint])
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    router_file = write_config(conf, cfg / "router-secure.json5")

    def client_file(name: str, role: str, **kw: Any) -> Path:
        c, _ = materialize(f"client-{role}.json5", pki, connect=[endpoint], **kw)
        return write_config(c, cfg / f"{name}.json5")

    # the daemons run exactly as the systemd units start them, with this test's env file
    state, out = tmp_path / "state", tmp_path / "certificates"
    env = unit_env(
        BPICERT_CONNECT=endpoint,
        BPICERT_NAMESPACE="sec",
        BPICERT_ROUTER_CONFIG=str(router_file),
        BPICERT_SERVICE_CONFIG=str(client_file("service", "service")),
        BPICERT_WORKER_CONFIG=str(client_file("worker", "worker")),
        BPICERT_STATE=str(state),
        BPICERT_CERTIFICATES=str(out),
    )
    ns = ["--namespace", "sec"]
    procs.start("router", *unit_argv("bpicert-router.service", env))
    procs.wait_event("router", "ready")
    procs.start("coordinator", *unit_argv("bpicert-coordinator.service", env))
    procs.start("aggregator", *unit_argv("bpicert-aggregator.service", env))
    procs.wait_event("coordinator", "ready")
    procs.wait_event("aggregator", "ready")

    def submit(config: Path, *extra: str) -> Any:
        return procs.run(
            "submit",
            str(job_spec),
            "--connect",
            endpoint,
            "--config",
            str(config),
            *ns,
            *extra,
            timeout=120,
        )

    # the coordinator answers an operator: the ledger is reachable and empty
    operator = client_file("operator", "operator")
    st = procs.run("status", "--json", "--connect", endpoint, "--config", str(operator), *ns)
    assert st.returncode == 0 and json.loads(st.stdout) == [], st.stderr[-2000:]

    no_cert = {
        "transport/link/tls/enable_mtls": False,
        "transport/link/tls/connect_private_key": None,
        "transport/link/tls/connect_certificate": None,
    }
    refused_clients = {
        "no client certificate": client_file("no-cert", "operator", edits=no_cert),
        "wrong password": client_file("bad-password", "operator", password="guess"),
        "worker credentials": client_file("worker-submits", "worker"),
    }
    for why, config in refused_clients.items():
        res = submit(config)
        assert res.returncode != 0, f"{why}: submit succeeded: {res.stdout}"
        assert res.stderr.strip().startswith("error:"), (why, res.stderr[-2000:])
        assert _ledger_jobs(state) == [], f"{why}: the ledger changed"

    # a worker with valid credentials completes an operator's job
    # the documented --compute extension point gives the worker conftest's compute target
    worker = unit_argv("bpicert-worker@.service", env)
    procs.start("worker-0", *worker, "--compute", DAEMON_COMPUTE)
    res = submit(operator, "--wait")
    assert res.returncode == 0, res.stderr[-3000:]
    job_id, certificate = res.stdout.split()
    assert (Path(certificate) / "regions.parquet").is_file()
    assert _ledger_jobs(state) == [(job_id, "done")]
    leased_by = {
        e.get("worker_id") for e in procs.events("coordinator") if e.get("event") == "units-leased"
    }
    assert len(leased_by) == 1
