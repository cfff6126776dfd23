"""gRPC client of a space's global map (``GlobalMap`` of control.proto): its status, its anchors, forgetting a
device. The calls raise ``grpc.RpcError``; the registry turns them into errors that name the space."""

from __future__ import annotations

import grpc

from arcoord.common.control import channel
from arcoord.common.errors import OrchestratorError
from arcoord.common.pb import bus_pb2, control_pb2, control_pb2_grpc

STATUS_TIMEOUT_S = 2.0
CALL_TIMEOUT_S = 5.0


class GlobalMapUnavailableError(OrchestratorError):
    """The space's global map is not serving, or did not answer."""


class AnchorRefusedError(OrchestratorError):
    """The global map refused an anchor request (``status``: its ``AnchorStatus``, for the ``op`` asked)."""

    def __init__(self, status: int, op: int, message: str):
        super().__init__(message)
        self.status = status
        self.op = op


def space_status(
    address: str, timeout_s: float = STATUS_TIMEOUT_S, tls=None, tls_name: str = ""
) -> control_pb2.SpaceStatus:
    """``tls``: the orchestrator's ``BusSettings``, ``tls_name`` the name the global map's certificate holds
    (``arcoord.common.control.channel``); no ``tls``: plain."""
    with channel(address, tls, tls_name) as open_channel:
        return control_pb2_grpc.GlobalMapStub(open_channel).Status(control_pb2.SpaceStatusRequest(), timeout=timeout_s)


def anchors(
    address: str, request: bus_pb2.AnchorRequest, timeout_s: float = CALL_TIMEOUT_S, tls=None, tls_name: str = ""
) -> bus_pb2.AnchorReply:
    with channel(address, tls, tls_name) as open_channel:
        return control_pb2_grpc.GlobalMapStub(open_channel).Anchors(request, timeout=timeout_s)


def forget_device(
    address: str, device: str, timeout_s: float = CALL_TIMEOUT_S, tls=None, tls_name: str = ""
) -> control_pb2.ForgetDeviceReply:
    with channel(address, tls, tls_name) as open_channel:
        return control_pb2_grpc.GlobalMapStub(open_channel).ForgetDevice(
            control_pb2.ForgetDeviceRequest(device=device), timeout=timeout_s
        )


def rpc_failure(exc: grpc.RpcError) -> str:
    """``CODE: details`` of a failed call, on one line."""
    details = (exc.details() or "").replace("\n", " ").strip() if hasattr(exc, "details") else ""
    return f"{exc.code().name}: {details}" if details else exc.code().name
