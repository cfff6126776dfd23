"""Access control on the bus, on real routers with the rendered rules (``busacl``) over mutual TLS.

Two topologies, each test run on both. The design's for devices that come and go: a shared router (gateway,
orchestrator), a router per device pipeline (devices ``a`` and ``b`` of space ``lab``: decoder, engine, selector
each) and the space's router (its global map), both linked up to the shared one. And a fixed deployment's
(``docker compose``): one router whose rules name every service of its static pipelines. Every service is a
client with its own certificate. ``Fleet`` runs the
legitimate services, subscribed to what they may read and answering what they may answer; attackers are
further sessions with the same certificates, trying every operation outside their grant.
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import pytest
import zenoh

from arcoord.common import busacl, keys
from arcoord.common.bus import client_settings, open_router, open_session
from arcoord.common.buspki import BusCA
from arcoord.common.net import free_port

SPACE, A, B, ENGINE = "lab", "a", "b", "vio"
PROPAGATION_S = 1.0  # declarations crossing three routers
FORGED, LEGIT, HONEYPOT = b"forged", b"legit", b"honeypot"
GET_TIMEOUT_S = 1.0


def grants(topology: str = "tenant routers") -> dict[str, busacl.Grant]:
    """Every service of the fleet by its certificate's common name (a benchmark's observer on the shared router
    of the tenant routers, as a local stack has one)."""
    roles = {busacl.GATEWAY: busacl.gateway_grant(), busacl.ORCHESTRATOR: busacl.orchestrator_grant(),
             busacl.globalmap_cn(SPACE): busacl.globalmap_grant(SPACE)}  # fmt: skip
    if topology == "tenant routers":
        roles[busacl.OBSERVER] = busacl.observer_grant()
    for device in (A, B):
        roles[busacl.decoder_cn(SPACE, device)] = busacl.decoder_grant(SPACE, device)
        roles[busacl.engine_cn(SPACE, device, ENGINE)] = busacl.engine_grant(SPACE, device, ENGINE)
        roles[busacl.selector_cn(SPACE, device)] = busacl.selector_grant(SPACE, device)
    return roles


def concrete_keys() -> list[str]:
    """One key of every kind the services use, for both devices."""
    out = []
    for device in (A, B):
        out += [keys.imu(SPACE, device), keys.video(SPACE, device), keys.frame(SPACE, device),
                keys.frame_meta(SPACE, device), keys.engine_pose(SPACE, device, ENGINE),
                keys.engine_pose(SPACE, device, "orbslam3"), keys.keyframe(SPACE, device, ENGINE),
                keys.selected_pose(SPACE, device), keys.keyframe_request(SPACE, device),
                keys.admission(SPACE, device), keys.alignment(SPACE, device, ENGINE, 0),
                keys.anchor_request(SPACE, device)]  # fmt: skip
    return out + [keys.anchor(SPACE, "cup")]


def wildcards() -> list[str]:
    """The wide declarations an attacker may try, beside the concrete keys."""
    return [keys.ALL_IMU, keys.ALL_VIDEO, keys.ALL_ENGINE_POSES, keys.ALL_KEYFRAMES, keys.ALL_SELECTED_POSES,
            keys.ALL_KEYFRAME_REQUESTS, keys.ALL_ADMISSIONS, keys.ALL_ALIGNMENTS, keys.ALL_ANCHORS,
            keys.ALL_ANCHOR_REQUESTS, keys.keyframes_of_space(SPACE), keys.engine_poses_of_space(SPACE),
            keys.alignments_of_space(SPACE), keys.anchors(SPACE), f"{keys.ROOT}/{SPACE}/{B}/**", "arcoord/**",
            "**"]  # fmt: skip


def within(key: str, allowed) -> bool:
    return any(zenoh.KeyExpr(a).includes(zenoh.KeyExpr(key)) for a in allowed)


class Fleet:
    """The routers of ``topology`` ("tenant routers": four; "one router": one), and the legitimate services
    recording what reaches them."""

    def __init__(self, folder: Path, topology: str = "tenant routers"):
        self._exit = contextlib.ExitStack()
        self.lock = threading.Lock()
        self.received: list[tuple[str, str, bytes]] = []  # (service, key, payload) of every sample and reply
        self.routers: dict[str, zenoh.Session] = {}
        ca = BusCA.create()
        self.grants = grants(topology)
        cns = [busacl.SHARED_ROUTER, busacl.PIPELINE_ROUTER, busacl.SPACE_ROUTER, *self.grants]
        self.ids = {cn: ca.issue(folder, cn) for cn in cns}
        if topology == "one router":
            one = self._router(busacl.SHARED_ROUTER, busacl.static_router_acl(SPACE, {A: [ENGINE], B: [ENGINE]}))
            self.endpoint = dict.fromkeys(self.grants, one)
        else:
            self._tenant_routers()
        self.services = {cn: self.open(cn) for cn in self.grants}
        self.services["gateway2"] = self.open(busacl.GATEWAY)  # the gateway scales out: a second one listens
        for cn, session in self.services.items():
            grant = self.grants.get(cn, self.grants[busacl.GATEWAY])
            for key in grant.subscribes:
                session.declare_subscriber(key, self._recorder(cn))
            for key in grant.answers:
                session.declare_queryable(key, lambda query: query.reply(query.key_expr, LEGIT))
        time.sleep(PROPAGATION_S)

    def _tenant_routers(self) -> None:
        shared = self._router(busacl.SHARED_ROUTER, busacl.shared_router_acl(observer=True))
        self.endpoint = {busacl.GATEWAY: shared, busacl.ORCHESTRATOR: shared, busacl.OBSERVER: shared}
        space = self._router(busacl.SPACE_ROUTER, busacl.space_router_acl(SPACE), upstream=shared)
        self.endpoint[busacl.globalmap_cn(SPACE)] = space
        for device in (A, B):
            pipeline = self._router(
                busacl.PIPELINE_ROUTER, busacl.device_router_acl(SPACE, device, [ENGINE]), upstream=shared
            )
            for cn in (busacl.decoder_cn(SPACE, device), busacl.engine_cn(SPACE, device, ENGINE),
                       busacl.selector_cn(SPACE, device)):  # fmt: skip
                self.endpoint[cn] = pipeline

    def _router(self, cn: str, acl: dict, upstream: str = "") -> str:
        """A router, whose own session (which its rules do not filter) hears every put that passes them and
        answers every query that does, as the honeypot ``HONEYPOT``; its rules keep both hidden from others."""
        endpoint = f"tls/127.0.0.1:{free_port()}"
        fields = self.ids[cn].bus_fields()
        router = self._exit.enter_context(open_router(endpoint, {"access_control": acl}, connect=upstream, **fields))
        name = f"router@{endpoint}"
        self.routers[name] = router
        router.declare_subscriber("arcoord/**", self._recorder(name))
        router.declare_queryable("arcoord/**", lambda query: query.reply(query.key_expr, HONEYPOT))
        return endpoint

    def open(self, cn: str) -> zenoh.Session:
        return self._exit.enter_context(open_session(client_settings(self.endpoint[cn], **self.ids[cn].bus_fields())))

    def _recorder(self, service: str):
        def record(sample: zenoh.Sample) -> None:
            with self.lock:
                self.received.append((service, str(sample.key_expr), sample.payload.to_bytes()))

        return record

    def take(self, payload: bytes) -> list[tuple[str, str]]:
        """(service, key) of what reached the legitimate services with ``payload``, forgotten after."""
        with self.lock:
            taken = [(s, k) for s, k, p in self.received if p == payload]
            self.received = [r for r in self.received if r[2] != payload]
        return taken

    def legitimate_round(self) -> dict[str, list[str]]:
        """Every service puts each key it may publish; the keys put, by publisher."""
        put = {}
        for cn, session in self.services.items():
            grant = self.grants.get(cn)
            if grant is None:
                continue
            put[cn] = [k for k in concrete_keys() if within(k, grant.publishes)]
            for key in put[cn]:
                session.put(key, LEGIT)
        time.sleep(PROPAGATION_S)
        return put

    def close(self) -> None:
        self._exit.close()


@pytest.fixture(scope="module", params=["tenant routers", "one router"])
def fleet(request, tmp_path_factory):
    fleet = Fleet(tmp_path_factory.mktemp("busacl"), request.param)
    yield fleet
    fleet.close()


def ok_replies(session: zenoh.Session, key: str, payload: bytes | None = None) -> list[bytes]:
    replies = session.get(key, timeout=GET_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE)
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None and payload in (None, r.ok.payload.to_bytes())]


def test_every_service_reaches_its_own_keys_across_three_routers(fleet):
    put = fleet.legitimate_round()
    taken = fleet.take(LEGIT)
    received = {(s, k) for s, k in taken if s in fleet.services}
    assert {s for s, _ in taken} - set(fleet.services) == set(fleet.routers)  # the honeypots work
    # each legitimate sample reaches exactly the services whose grant covers its key (other devices' none)
    expected = set()
    for key in {k for keys_put in put.values() for k in keys_put}:
        for cn in fleet.services:
            grant = fleet.grants.get(cn, fleet.grants[busacl.GATEWAY])
            if within(key, grant.subscribes):
                expected.add((cn, key))
    assert received == expected
    assert (busacl.decoder_cn(SPACE, A), keys.video(SPACE, A)) in received
    assert (busacl.globalmap_cn(SPACE), keys.keyframe(SPACE, B, ENGINE)) in received
    assert ("gateway2", keys.selected_pose(SPACE, B)) in received
    # and every query a service makes is answered
    selector, gateway = fleet.services[busacl.selector_cn(SPACE, A)], fleet.services[busacl.GATEWAY]
    assert ok_replies(selector, keys.alignments_of_device(SPACE, A), LEGIT) == [LEGIT]
    for key in (keys.admission(SPACE, A), keys.anchor_request(SPACE, A), keys.anchors(SPACE)):
        assert ok_replies(gateway, key, LEGIT) == [LEGIT], key


def test_a_decoder_of_device_a_cannot_subscribe_to_or_get_device_b_video(fleet):
    attacker = fleet.open(busacl.decoder_cn(SPACE, A))
    got = []
    for key in (keys.video(SPACE, B), keys.ALL_VIDEO, f"{keys.ROOT}/{SPACE}/{B}/**"):
        attacker.declare_subscriber(key, got.append)
    time.sleep(PROPAGATION_S)
    fleet.services[busacl.GATEWAY].put(keys.video(SPACE, B), LEGIT)
    time.sleep(PROPAGATION_S)
    assert got == []
    assert ok_replies(attacker, keys.video(SPACE, B)) == []  # not even from its own router's honeypot
    assert (busacl.decoder_cn(SPACE, B), keys.video(SPACE, B)) in fleet.take(LEGIT)


def test_no_operation_outside_a_services_own_keys_is_allowed(fleet, record_property):
    """Every service, as an attacker, tries every operation on every key it may not touch: 0 succeed."""
    attempts = {"put": 0, "subscribe": 0, "get": 0, "queryable": 0}
    sent = 0  # forged puts the attacker's client did send (it knew a matching subscriber), refused by a router
    caught: list[tuple[str, str, str]] = []
    attackers = {cn: (fleet.open(cn), fleet.open(cn)) for cn in fleet.grants}  # one to publish, one to listen
    for cn, (_, listener) in attackers.items():
        grant = fleet.grants[cn]
        for key in concrete_keys() + wildcards():
            if not within(key, grant.subscribes):
                attempts["subscribe"] += 1
                listener.declare_subscriber(key, lambda s, cn=cn, key=key: caught.append((cn, "subscribe", key)))
            if not within(key, grant.answers):
                attempts["queryable"] += 1
                listener.declare_queryable(key, lambda q: q.reply(q.key_expr, FORGED))
    time.sleep(PROPAGATION_S)
    for cn, (publisher, listener) in attackers.items():
        grant = fleet.grants[cn]
        for key in concrete_keys():
            if not within(key, grant.publishes):
                attempts["put"] += 1
                forged = publisher.declare_publisher(key)
                sent += forged.matching_status.matching
                forged.put(FORGED)
            if not within(key, grant.queries):
                attempts["get"] += 1
                caught += [(cn, "get", key)] * len(ok_replies(publisher, key))
    time.sleep(PROPAGATION_S)
    # forged samples that reached a service, or passed a router's rules (its honeypot)
    caught += [(cn, "put", key) for cn, key in fleet.take(FORGED)]
    fleet.legitimate_round()  # what the attackers' subscriptions would catch
    fleet.take(LEGIT)
    # the legitimate queries, which the attackers' queryables would answer
    for cn, session in fleet.services.items():
        grant = fleet.grants.get(cn, fleet.grants[busacl.GATEWAY])
        for key in concrete_keys() + wildcards():
            if within(key, grant.queries):
                caught += [(cn, "answered", key)] * len(ok_replies(session, key, FORGED))
    record_property("attempts", attempts)
    record_property("forged_puts_sent", sent)
    assert sum(attempts.values()) > 1000 and sent > 0, (attempts, sent)
    assert caught == [], f"{len(caught)} of {sum(attempts.values())} operations outside their keys allowed: {caught}"


def test_only_the_gateway_receives_selected_poses_and_only_the_selector_publishes_them(fleet):
    pose_a = keys.selected_pose(SPACE, A)
    # (and a benchmark's observer, which reads what it scores)
    readers = {cn: fleet.open(cn) for cn in fleet.grants if cn not in (busacl.GATEWAY, busacl.OBSERVER)}
    got = []
    for cn, session in readers.items():
        session.declare_subscriber(pose_a, lambda s, cn=cn: got.append(cn))
    time.sleep(PROPAGATION_S)
    for cn in fleet.grants:  # each service in turn puts device a's selected pose
        fleet.services[cn].put(pose_a, cn.encode())
    time.sleep(PROPAGATION_S)
    assert got == []
    with fleet.lock:
        at_gateway = {p.decode() for s, k, p in fleet.received if s == "gateway2" and k == pose_a}
    assert at_gateway == {busacl.selector_cn(SPACE, A)}


def test_only_the_global_map_publishes_alignments_and_an_engine_only_its_own_keys(fleet):
    engine_a = fleet.open(busacl.engine_cn(SPACE, A, ENGINE))
    for cn in fleet.grants:  # fresh sessions: a session's own subscribers hear its puts without any router
        fleet.open(cn).put(keys.alignment(SPACE, A, ENGINE, 7), cn.encode())
    for key in (keys.engine_pose(SPACE, B, ENGINE), keys.engine_pose(SPACE, A, "orbslam3"),
                keys.keyframe(SPACE, B, ENGINE), keys.selected_pose(SPACE, A), keys.frame(SPACE, A)):  # fmt: skip
        engine_a.put(key, b"engine")
    time.sleep(PROPAGATION_S)
    with fleet.lock:
        at_services = [(s, k, p) for s, k, p in fleet.received if s in fleet.services]
    alignments = {(s, p.decode()) for s, k, p in at_services if k == keys.alignment(SPACE, A, ENGINE, 7)}
    from_engine = [(s, k) for s, k, p in at_services if p == b"engine"]
    readers = {busacl.selector_cn(SPACE, A)} | ({busacl.OBSERVER} & set(fleet.grants))  # a benchmark's listener
    assert alignments == {(reader, busacl.globalmap_cn(SPACE)) for reader in readers}
    assert from_engine == []


def test_only_the_orchestrator_announces_and_answers_admissions(fleet):
    for cn in fleet.grants:
        fleet.services[cn].put(keys.admission(SPACE, A), cn.encode())
    time.sleep(PROPAGATION_S)
    with fleet.lock:
        heard = {p.decode() for s, k, p in fleet.received if s == "gateway2" and k == keys.admission(SPACE, A)}
    assert heard == {busacl.ORCHESTRATOR}
    answers = ok_replies(fleet.services["gateway2"], keys.admission(SPACE, A))
    # the orchestrator's, and the shared router's own session's (the honeypot answers what its rules let in);
    # none from the attackers' queryables of the tests above
    assert sorted(answers) == [HONEYPOT, LEGIT]


def test_the_rules_name_the_wildcards_the_services_declare():
    acl = busacl.device_router_acl(SPACE, A, [ENGINE])
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert acl["default_permission"] == "deny"
    # the selector may hear the gateway's one subscription for every device's selected pose, or it sends none
    assert keys.ALL_SELECTED_POSES in rules[f"{busacl.selector_cn(SPACE, A)}:hear-subscribers"]["key_exprs"]
    assert rules[f"{busacl.SHARED_ROUTER}:receive"]["key_exprs"] == sorted(busacl.device_outputs(SPACE, A))
    assert {s["id"] for s in acl["subjects"]} == {busacl.decoder_cn(SPACE, A), busacl.selector_cn(SPACE, A),
                                                 busacl.engine_cn(SPACE, A, ENGINE), busacl.SHARED_ROUTER}
