"""Which session of each device is admitted: what the orchestrator announces on the bus and gateways check.

A token verifies for its whole lifetime, so a signature alone cannot tell a deleted or re-registered device's
old token from its current one. The orchestrator therefore keeps, per device, the session id of its current
registration and shows it on the device's key ``arcoord/<space>/<device>/admission`` (an ``Admission``):

* it *puts* the record on registration, and a record with ``session_id`` 0 on unregistration, so every
  gateway closes a session the device no longer holds at once;
* it *answers queries* on those keys, so a gateway checks each hello, including after its own restart;
  a device it never admitted (or forgot on its restart) is answered with ``session_id`` 0.

``AdmissionBoard`` is that announcer; ``decode`` reads a record. A gateway admits a token only if the answer's
session id is the token's ``sid``.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from arcoord.common import keys
from arcoord.common.bus import parse, reliable_publisher
from arcoord.common.errors import BusError, KeyExprError
from arcoord.common.pb import bus_pb2

log = logging.getLogger(__name__)

NOT_REGISTERED = 0


def record(space: str, device: str, session_id: int, expires_at: int = 0) -> bus_pb2.Admission:
    return bus_pb2.Admission(space=space, device=device, session_id=session_id, expires_at=int(expires_at))


def decode(sample: zenoh.Sample) -> bus_pb2.Admission:
    """The ``Admission`` of a sample or reply on an admission key, checked against that key (``BusError``)."""
    try:
        space, device, rest = keys.parse_device_key(str(sample.key_expr))
    except KeyExprError as exc:
        raise BusError(str(exc)) from None
    admission = parse(bus_pb2.Admission, sample)
    if rest != "admission" or (admission.space, admission.device) != (space, device):
        raise BusError(f"{sample.key_expr}: an admission of {admission.space}/{admission.device}")
    return admission


class AdmissionBoard:
    """The current session of every registered device, announced and answered on the bus; thread-safe.

    ``admit`` on registration, ``revoke`` on unregistration; ``close`` withdraws the queryable.
    """

    def __init__(self, session: zenoh.Session):
        self._bus = session
        self._admitted: dict[tuple[str, str], bus_pb2.Admission] = {}
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(keys.ALL_ADMISSIONS, self._on_query)

    def admit(self, space: str, device: str, session_id: int, expires_at: int) -> None:
        admission = record(space, device, session_id, expires_at)
        with self._lock:
            self._admitted[(space, device)] = admission
        self._announce(admission)

    def revoke(self, space: str, device: str) -> None:
        with self._lock:
            self._admitted.pop((space, device), None)
        self._announce(record(space, device, NOT_REGISTERED))

    def _announce(self, admission: bus_pb2.Admission) -> None:
        key = keys.admission(admission.space, admission.device)
        publisher = reliable_publisher(self._bus, key)
        try:
            publisher.put(admission.SerializeToString())
        finally:
            publisher.undeclare()

    def _on_query(self, query: zenoh.Query) -> None:  # a Zenoh thread
        try:
            space, device, rest = keys.parse_device_key(str(query.key_expr))
            if rest != "admission":
                raise KeyExprError(f"{query.key_expr} is not an admission key")
            keys.check_id(space, "space")
            keys.check_device_id(device)
        except KeyExprError as exc:  # a wildcard or a foreign key: one device per query
            log.warning("admission query on %s not answered: %s", query.key_expr, exc)
            return
        with self._lock:
            admission = self._admitted.get((space, device)) or record(space, device, NOT_REGISTERED)
        try:
            query.reply(keys.admission(space, device), admission.SerializeToString())
        except zenoh.ZError as exc:
            log.warning("admission query on %s: reply failed: %s", query.key_expr, exc)

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except zenoh.ZError:
            pass
