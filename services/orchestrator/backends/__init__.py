"""Where per-device services run: one ``Backend`` interface, chosen by name (``local``, ``static``; later
``kubernetes``)."""

from arcoord.orchestrator.backends.base import (
    BACKENDS,
    ENGINE_PRESETS,
    Backend,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    ServicePlan,
    ServiceState,
    ServiceStatus,
    VideoSpec,
    create_backend,
    device_plan,
)

__all__ = [
    "BACKENDS",
    "ENGINE_PRESETS",
    "Backend",
    "DeviceHandle",
    "DeviceId",
    "DeviceSpec",
    "ServicePlan",
    "ServiceState",
    "ServiceStatus",
    "VideoSpec",
    "create_backend",
    "device_plan",
]
