"""Access control on the bus: which role may put, subscribe, query and answer which keys, as Zenoh ACL.

Zenoh reads a router's access control once, when it starts, while devices (and spaces) come and go at run
time. So the rules follow the topology (see ``services/orchestrator/README.md``, "An authenticated bus"):

* the **shared router** serves the gateway, the orchestrator and the tenants' routers, with static rules
  per role (``shared_router_acl``): it knows roles, not devices;
* each **device pipeline** has a router of its own, started with the pipeline, whose rules name that one
  device (``device_router_acl``): its decoder, engines and selector reach the bus only through it, each may
  touch only its own keys of that device, and the link up to the shared router carries only that device's
  data. Each **space**'s global map likewise sits behind its space's router (``space_router_acl``).

Subjects are matched by the common name of their certificate (mutual TLS, ``buspki``), which names the role
and, for a tenant's services, the tenant: ``decoder.<space>.<device>`` (ids never hold a ``.``).

Two properties of Zenoh 1.10 shape the rules, both measured (``services/common/tests/test_busacl.py``):

* a declaration (subscriber, queryable, query) wider than the keys a rule allows is refused whole, so the
  rules name the wildcards the services declare (``keys.ALL_*``, ``keys.*_of_space``), not only their keys;
* a publisher sends nothing until its router tells it of a matching subscriber (write-side filtering), and
  that declaration is checked on egress: without it 0 of 6 puts arrived. ``acl`` therefore lets a router pass
  to each publisher (and querier) the declarations of the subscribers (queryables) it may feed, by key
  intersection over every subject of that router.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import zenoh

from arcoord.common import keys

# Common names of the roles that are not a tenant's.
GATEWAY = "gateway"
ORCHESTRATOR = "orchestrator"
SHARED_ROUTER = "router"  # the shared router's own certificate: the tenants' routers accept their upstream by it
PIPELINE_ROUTER = "pipeline-router"  # a device pipeline's router, as the shared router sees it
SPACE_ROUTER = "space-router"  # a space's router (its global map's), as the shared router sees it
# A benchmark's own listener on a local stack (`arcoord demo`, `bench coordination`): it reads what it scores.
# Only the stack that runs the benchmark issues it; a deployment's routers know no such role.
OBSERVER = "observer"
# An idle pooled process's certificate (the local backend's warm pool): its control server presents it until the
# process is assigned a device and that device's certificate. No rule names it, so no router lets it do anything.
POOL = "pool"


def globalmap_cn(space: str) -> str:
    return f"globalmap.{keys.check_id(space, 'space')}"


def decoder_cn(space: str, device: str) -> str:
    return f"decoder.{keys.check_id(space, 'space')}.{keys.check_device_id(device)}"


def engine_cn(space: str, device: str, engine: str) -> str:
    return f"engine.{keys.check_id(space, 'space')}.{keys.check_device_id(device)}.{keys.check_id(engine, 'engine')}"


def selector_cn(space: str, device: str) -> str:
    return f"selector.{keys.check_id(space, 'space')}.{keys.check_device_id(device)}"


@dataclasses.dataclass(frozen=True)
class Grant:
    """What one subject of a router may do, as key expressions, seen from that router.

    ``subscribes`` and ``answers`` are the key expressions it declares (its wildcards); ``receives`` and
    ``asked`` are the keys delivered to it, narrower for a neighbouring router that forwards other services'
    wide declarations but may be fed one tenant's keys only (empty: the same as declared).
    """

    publishes: tuple[str, ...] = ()  # put and delete
    subscribes: tuple[str, ...] = ()
    receives: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()  # get, and the replies
    answers: tuple[str, ...] = ()  # queryables, and the replies they send
    asked: tuple[str, ...] = ()

    @property
    def delivered(self) -> tuple[str, ...]:
        return self.receives or self.subscribes

    @property
    def queried(self) -> tuple[str, ...]:
        return self.asked or self.answers


# -- the roles ---------------------------------------------------------------------------------------


def gateway_grant() -> Grant:
    """The shared gateway: every device's IMU and video in; poses, keyframe requests, anchors, admissions out."""
    return Grant(
        publishes=(keys.ALL_IMU, keys.ALL_VIDEO),
        subscribes=(keys.ALL_SELECTED_POSES, keys.ALL_KEYFRAME_REQUESTS, keys.ALL_ANCHORS, keys.ALL_ADMISSIONS),
        queries=(keys.ALL_ADMISSIONS, keys.ALL_ANCHORS, keys.ALL_ANCHOR_REQUESTS),
    )


def orchestrator_grant() -> Grant:
    """The orchestrator announces and answers admissions, and nothing else."""
    return Grant(publishes=(keys.ALL_ADMISSIONS,), answers=(keys.ALL_ADMISSIONS,))


def observer_grant() -> Grant:
    """A benchmark's listener: every space's keyframes, engine and selected poses and alignments, read only."""
    return Grant(subscribes=(keys.ALL_KEYFRAMES, keys.ALL_ENGINE_POSES, keys.ALL_SELECTED_POSES, keys.ALL_ALIGNMENTS))


def decoder_grant(space: str, device: str) -> Grant:
    return Grant(
        subscribes=(keys.imu(space, device), keys.video(space, device)),
        publishes=(keys.frame(space, device), keys.frame_meta(space, device), keys.keyframe_request(space, device)),
    )


def engine_grant(space: str, device: str, engine: str) -> Grant:
    return Grant(
        subscribes=(keys.frame(space, device),),
        publishes=(keys.engine_pose(space, device, engine), keys.keyframe(space, device, engine)),
    )


def selector_grant(space: str, device: str) -> Grant:
    return Grant(
        subscribes=(keys.frame_meta(space, device), keys.engine_poses(space, device),
                    keys.alignments_of_device(space, device)),
        queries=(keys.alignments_of_device(space, device),),
        publishes=(keys.selected_pose(space, device),),
    )  # fmt: skip


def globalmap_grant(space: str) -> Grant:
    return Grant(
        subscribes=(keys.keyframes_of_space(space), keys.engine_poses_of_space(space)),
        publishes=(keys.alignments_of_space(space), keys.anchors(space)),
        answers=(keys.anchor_requests(space), keys.anchors(space), keys.alignments_of_space(space)),
    )


def device_outputs(space: str, device: str) -> tuple[str, ...]:
    """What leaves a device's pipeline: its engines' poses and keyframes, its selected pose, keyframe requests."""
    return (
        keys.engine_poses(space, device), keys.keyframes_of_device(space, device),
        keys.selected_pose(space, device), keys.keyframe_request(space, device),
    )  # fmt: skip


def pipeline_upstream_grant(space: str, device: str) -> Grant:
    """The shared router, seen from a device's router: it feeds the device's IMU, video and alignments in,
    forwards the gateway's and the global map's wide declarations, and receives the device's outputs only."""
    return Grant(
        publishes=(keys.imu(space, device), keys.video(space, device), keys.alignments_of_device(space, device)),
        subscribes=(keys.ALL_SELECTED_POSES, keys.ALL_KEYFRAME_REQUESTS,
                    keys.keyframes_of_space(space), keys.engine_poses_of_space(space)),
        receives=device_outputs(space, device),
        answers=(keys.alignments_of_space(space),),
        asked=(keys.alignments_of_device(space, device),),
    )  # fmt: skip


def space_upstream_grant(space: str) -> Grant:
    """The shared router, seen from a space's router: the space's keyframes and engine poses in, queries on
    the space's map, and the space's alignments and anchors out."""
    return Grant(
        publishes=(keys.keyframes_of_space(space), keys.engine_poses_of_space(space)),
        queries=(keys.anchor_requests(space), keys.anchors(space), keys.alignments_of_space(space)),
        subscribes=(keys.ALL_ANCHORS, keys.alignments_of_space(space)),
        receives=(keys.alignments_of_space(space), keys.anchors(space)),
    )


def pipeline_router_grant() -> Grant:
    """Any device's router, seen from the shared router (whose rules are static): device-shaped keys only."""
    return Grant(
        publishes=(keys.ALL_ENGINE_POSES, keys.ALL_KEYFRAMES, keys.ALL_SELECTED_POSES, keys.ALL_KEYFRAME_REQUESTS),
        subscribes=(keys.ALL_IMU, keys.ALL_VIDEO, keys.ALL_ALIGNMENTS),
        queries=(keys.ALL_ALIGNMENTS,),
    )


def space_router_grant() -> Grant:
    """Any space's router, seen from the shared router: global-map-shaped keys only."""
    return Grant(
        publishes=(keys.ALL_ALIGNMENTS, keys.ALL_ANCHORS),
        subscribes=(keys.ALL_KEYFRAMES, keys.ALL_ENGINE_POSES),
        answers=(keys.ALL_ANCHOR_REQUESTS, keys.ALL_ANCHORS, keys.ALL_ALIGNMENTS),
    )


# -- the routers' rules ------------------------------------------------------------------------------


def shared_router_acl(observer: bool = False) -> dict:
    """The shared router's ``access_control``: static, per role (with ``observer``, a benchmark's listener too)."""
    subjects = {GATEWAY: gateway_grant(), ORCHESTRATOR: orchestrator_grant(),
                PIPELINE_ROUTER: pipeline_router_grant(), SPACE_ROUTER: space_router_grant()}  # fmt: skip
    if observer:
        subjects[OBSERVER] = observer_grant()
    return acl(subjects)


def device_router_acl(space: str, device: str, engines: Iterable[str]) -> dict:
    """The ``access_control`` of one device's router: its decoder, ``engines`` and selector, and the link up."""
    subjects = {decoder_cn(space, device): decoder_grant(space, device),
                selector_cn(space, device): selector_grant(space, device)}  # fmt: skip
    for engine in engines:
        subjects[engine_cn(space, device, engine)] = engine_grant(space, device, engine)
    subjects[SHARED_ROUTER] = pipeline_upstream_grant(space, device)
    return acl(subjects)


def space_router_acl(space: str) -> dict:
    """The ``access_control`` of one space's router: its global map, and the link up."""
    return acl({globalmap_cn(space): globalmap_grant(space), SHARED_ROUTER: space_upstream_grant(space)})


def static_router_acl(space: str, devices: dict[str, Iterable[str]]) -> dict:
    """The ``access_control`` of one router serving a fixed deployment (``docker compose``: its static pipelines):
    the gateway, the orchestrator, ``space``'s global map and each device's decoder, engines and selector, by
    device (``devices``: device -> its engines). No tenant routers: the devices are known when the router starts."""
    subjects = {GATEWAY: gateway_grant(), ORCHESTRATOR: orchestrator_grant(),
                globalmap_cn(space): globalmap_grant(space)}  # fmt: skip
    for device, engines in devices.items():
        subjects[decoder_cn(space, device)] = decoder_grant(space, device)
        subjects[selector_cn(space, device)] = selector_grant(space, device)
        for engine in engines:
            subjects[engine_cn(space, device, engine)] = engine_grant(space, device, engine)
    return acl(subjects)


def _intersecting(declared: Iterable[str], used: Iterable[str]) -> list[str]:
    used_exprs = [zenoh.KeyExpr(k) for k in used]
    return [d for d in declared if any(zenoh.KeyExpr(d).intersects(u) for u in used_exprs)]


def acl(subjects: dict[str, Grant]) -> dict:
    """A Zenoh ``access_control`` object: default deny, and for each subject (a certificate's common name)
    the rules of its grant, plus the declarations of the others that it needs to hear (see the module's doc)."""
    rules, policies = [], []
    for cn, grant in subjects.items():
        others = [g for other, g in subjects.items() if other != cn]
        heard_subscribers = _intersecting({k for g in others for k in g.subscribes}, grant.publishes)
        heard_queryables = _intersecting({k for g in others for k in g.answers}, grant.queries)
        wanted = [
            ("put", ["put", "delete"], "ingress", grant.publishes),
            ("subscribe", ["declare_subscriber"], "ingress", grant.subscribes),
            ("receive", ["put", "delete"], "egress", grant.delivered),
            ("query", ["query"], "ingress", grant.queries),
            ("replies", ["reply"], "egress", grant.queries),
            ("queryable", ["declare_queryable"], "ingress", grant.answers),
            ("asked", ["query"], "egress", grant.queried),
            ("reply", ["reply"], "ingress", grant.queried),
            ("hear-subscribers", ["declare_subscriber"], "egress", heard_subscribers),
            ("hear-queryables", ["declare_queryable"], "egress", heard_queryables),
        ]
        ids = []
        for name, messages, flow, key_exprs in wanted:
            if key_exprs:
                ids.append(f"{cn}:{name}")
                rules.append({"id": ids[-1], "messages": messages, "flows": [flow], "permission": "allow",
                              "key_exprs": sorted(set(key_exprs))})  # fmt: skip
        policies.append({"id": f"{cn}:policy", "rules": ids, "subjects": [cn]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": cn, "cert_common_names": [cn]} for cn in subjects],
        "policies": policies,
    }
