"""Settings of the selector (``python -m arcoord.selector``), from ``ARCOORD_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import field_validator

from arcoord.common.errors import KeyExprError
from arcoord.common.keys import check_id
from arcoord.common.settings import CalibratedDeviceSettings

SHIPPED_MODELS = "shipped"  # ARCOORD_SELECTOR_MODEL's default: the models that ship with arcoord
# where they are: the selector image's copy, then the source tree's (deploy/selector-models)
SHIPPED_MODEL_DIRS = (
    Path("/opt/arcoord/selector-models"),
    Path(__file__).resolve().parents[2] / "deploy" / "selector-models",
)


def shipped_models_dir() -> Path | None:
    """The directory of the shipped selector models (one per standard engine set), None where there is none."""
    return next((d for d in SHIPPED_MODEL_DIRS if any(d.glob("*.pt"))), None)


def parse_engine_names(value: str) -> tuple[str, ...]:
    """A comma list of engine names, checked as identifiers (``KeyExprError`` otherwise)."""
    return tuple(check_id(name.strip(), "engine") for name in value.split(",") if name.strip())


class SelectorSettings(CalibratedDeviceSettings):
    """A device's selector. ``engines`` (ARCOORD_ENGINES): the engines it reads, in order of preference;
    empty reads every engine of the device, preferring the first one heard. ``calibration``: the device's, whose
    ``T_body_cam`` turns the engines' body poses into the camera poses the device gets (none: identity).
    ``selector_model``: with a model, the learned policy reads the model's engines (``engines`` empty or the same;
    otherwise, or if the model cannot be read, it forwards and logs why). The default, ``shipped``, is the shipped
    model over ``engines`` where one ships (vio + ORB-SLAM3 mono-inertial, and with direct), else forwarding."""

    engines: str = ""
    max_lag_frames: int = 15  # an engine whose latest pose is this many frames behind no longer counts
    selector_model: str = SHIPPED_MODELS  # ARCOORD_SELECTOR_MODEL: a trained error model (.pt) or a directory of
    # them (the one over ARCOORD_ENGINES is taken): the learned policy; "shipped": the shipped one where one reads
    # ARCOORD_ENGINES; empty: forward
    switch_hysteresis: float = 0.8  # learned policy: switch when another engine is predicted under this share
    min_dwell_frames: int = 10  # learned policy: frames followed before a switch for accuracy alone
    fuse: bool = False  # learned policy: average the engines' steps by predicted error (off: on the held-out
    # suite it lost to following one engine, see switching.py)
    anchor: bool = True  # learned policy: pull the output's position toward the engines' consensus (switching.py)

    @field_validator("engines")
    @classmethod
    def _valid_engines(cls, value: str) -> str:
        try:
            return ",".join(parse_engine_names(value))
        except KeyExprError as exc:
            raise ValueError(str(exc)) from None

    @property
    def engine_names(self) -> tuple[str, ...]:
        return parse_engine_names(self.engines)
