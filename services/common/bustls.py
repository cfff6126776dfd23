"""Mutual TLS on every Zenoh link: the configuration entries for a service's CA, certificate and key.

Each service holds one certificate, signed by the bus's CA, whose common name is its role
(``arcoord.common.busacl``); it uses it both when it listens (a router, a listening peer) and when it
connects, and it accepts only peers whose certificate the same CA signed. Only ``tls/`` links are
opened or accepted, so a plain TCP endpoint left in a setting cannot open a hole beside them.
"""

from __future__ import annotations

TLS = "tls"
TCP = "tcp"


def tls_entries(ca: str, cert: str, key: str) -> dict[str, object]:
    """Zenoh configuration entries (path -> value) for mutual TLS with ``cert``/``key`` under ``ca`` (PEM paths)."""
    return {
        "transport/link/protocols": [TLS],
        "transport/link/tls/root_ca_certificate": ca,
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/listen_certificate": cert,
        "transport/link/tls/listen_private_key": key,
        "transport/link/tls/connect_certificate": cert,
        "transport/link/tls/connect_private_key": key,
        # a stolen certificate stays useful only until it expires, even on a link opened before
        "transport/link/tls/close_link_on_expiration": True,
        "transport/link/tls/verify_name_on_connect": True,
    }


def scheme_of(endpoint: str) -> str:
    """The link protocol of a Zenoh endpoint (``tls`` of ``tls/host:7447``)."""
    return endpoint.partition("/")[0].strip().lower()


def with_scheme(endpoint: str, scheme: str) -> str:
    """``endpoint`` on ``scheme`` (``tcp/h:1`` -> ``tls/h:1``)."""
    return f"{scheme}/{endpoint.partition('/')[2]}"


def check_endpoints(endpoints: list[str], tls: bool) -> None:
    """``ValueError`` naming the first endpoint whose protocol does not match ``tls`` (all ``tls/``, or none)."""
    wanted = TLS if tls else TCP
    for endpoint in endpoints:
        scheme = scheme_of(endpoint)
        if tls and scheme != TLS:
            raise ValueError(f"endpoint {endpoint!r} is not tls/...: with a bus certificate every link is TLS")
        if not tls and scheme == TLS:
            raise ValueError(f"endpoint {endpoint!r} needs ARCOORD_BUS__TLS_CA, _TLS_CERT and _TLS_KEY (or {wanted}/)")
