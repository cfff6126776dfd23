"""The selector's error model: each engine's RPE over the next frames, predicted from a feature row (torch).

The default is the paper's best configuration: an MLP of two hidden layers of 512 ReLU units, dropout
0.3, L2 regularisation 0.2 (Adam's weight decay), Adam at 1e-4, Huber loss, one output per engine;
``kind="lstm"`` is the recurrent variant kept for comparison (a two-layer LSTM over the last
``sequence_frames`` rows). The outputs are ``log(rpe_m + RPE_FLOOR_M)``: errors span two orders of
magnitude between engines and moments, and the log keeps a lost engine's metres from drowning the
centimetres that decide between two tracking ones. Targets an engine has no score for (not metric,
across an epoch change) are NaN and left out of the loss. Features are standardised with the training
set's mean and spread, stored with the weights and the feature schema; a model only accepts rows of
its schema.
"""

from __future__ import annotations

import pickle
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from arcoord.common.errors import ArcoordError
from arcoord.selector.features import FeatureSchema
from arcoord.selector.settings import shipped_models_dir

RPE_FLOOR_M = 1e-3  # 1 mm: below it errors are noise, and log(0) is not a target
MODEL_KINDS = ("mlp", "lstm")
FORMAT_VERSION = 1


class ModelError(ArcoordError):
    """A model file that cannot be read, or training data that cannot train one."""


@dataclass(frozen=True)
class TrainSettings:
    """The model's shape and its training (defaults: the paper's best MLP)."""

    kind: str = "mlp"
    hidden: int = 512
    dropout: float = 0.3
    weight_decay: float = 0.2
    learning_rate: float = 1e-4
    huber_delta: float = 1.0  # on the log error
    batch_size: int = 256
    max_epochs: int = 300
    patience: int = 15  # epochs without a better validation loss before training stops
    sequence_frames: int = 10  # the LSTM's input length
    seed: int = 0


class _Mlp(nn.Module):
    def __init__(self, inputs: int, outputs: int, s: TrainSettings):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(inputs, s.hidden), nn.ReLU(), nn.Dropout(s.dropout),
            nn.Linear(s.hidden, s.hidden), nn.ReLU(), nn.Dropout(s.dropout),
            nn.Linear(s.hidden, outputs),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, F) -> (B, E)
        return self.net(x)


class _Lstm(nn.Module):
    def __init__(self, inputs: int, outputs: int, s: TrainSettings):
        super().__init__()
        self.lstm = nn.LSTM(inputs, s.hidden, num_layers=2, batch_first=True, dropout=s.dropout)
        self.head = nn.Linear(s.hidden, outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, F) -> (B, E), from the last step
        out, _ = self.lstm(x)
        return self.head(out[:, -1])


def _network(kind: str, inputs: int, outputs: int, s: TrainSettings) -> nn.Module:
    if kind == "mlp":
        return _Mlp(inputs, outputs, s)
    if kind == "lstm":
        return _Lstm(inputs, outputs, s)
    raise ModelError(f"unknown model kind {kind!r} (one of {', '.join(MODEL_KINDS)})")


def sequences(rows: np.ndarray, length: int, starts: np.ndarray | None = None) -> np.ndarray:
    """(N, length, F): each row with the ``length - 1`` before it (the first rows repeat row 0).

    ``starts`` (N,) bool marks the first row of each sequence (a new recording): no window reaches
    back across one.
    """
    n = len(rows)
    first = np.zeros(n, np.int64)
    if starts is not None and n:
        marks = np.flatnonzero(np.asarray(starts, bool))
        first = marks[np.searchsorted(marks, np.arange(n), side="right") - 1] if marks.size else first
    idx = np.arange(n)[:, None] - np.arange(length - 1, -1, -1)[None, :]
    idx = np.maximum(idx, first[:, None])
    return rows[idx]


class ErrorModel:
    """A trained network with its feature standardisation and schema: rows in, predicted RPE (m) out."""

    def __init__(self, network: nn.Module, schema: FeatureSchema, settings: TrainSettings,
                 mean: np.ndarray, std: np.ndarray, report: dict | None = None):  # fmt: skip
        self.network = network.eval()
        self.schema = schema
        self.settings = settings
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)
        self.report = dict(report or {})
        self._layers: list[tuple[np.ndarray, np.ndarray, bool]] | None = None
        self._layers_version: tuple[int, ...] | None = None
        self._parameters = list(self.network.parameters())  # the tensors themselves: training changes them in place

    @property
    def engines(self) -> tuple[str, ...]:
        return self.schema.engines

    def _inputs(self, rows: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self._standardised(rows))

    def _standardised(self, rows: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray((np.asarray(rows, np.float32) - self.mean) / self.std)

    def predict_log(self, rows: np.ndarray) -> np.ndarray:
        """log(rpe_m + floor) per engine: (N, E) for rows (N, F), or (N, T, F) sequences for an LSTM.

        An MLP in eval mode runs in numpy on a copy of its weights (taken again whenever torch changed
        them): live, on two cores shared with the engines, torch's per-operator dispatch made the
        network 0.56 ms of CPU per frame p50 of the selector's 1.1 ms; the result is the same to float
        rounding (tested).
        """
        layers = self._numpy_layers()
        if layers is None:
            with torch.no_grad():
                return self.network(self._inputs(rows)).numpy()
        x = self._standardised(rows)
        for weight_t, bias, relu in layers:
            x = x @ weight_t + bias
            if relu:
                np.maximum(x, 0.0, out=x)
        return x

    def _numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray, bool]] | None:
        """The MLP's (W^T, b, ReLU after) per linear layer, or None (another kind, or training mode)."""
        net = self.network
        if not isinstance(net, _Mlp) or net.training:
            return None
        version = tuple(p._version for p in self._parameters)  # (not net.parameters(): walking the modules cost more)
        if self._layers_version != version:
            layers: list[tuple[np.ndarray, np.ndarray, bool]] = []
            for module in net.net:
                if isinstance(module, nn.Linear):
                    weight_t = np.ascontiguousarray(module.weight.detach().numpy().T, np.float32)
                    layers.append((weight_t, module.bias.detach().numpy().astype(np.float32), False))
                elif isinstance(module, nn.ReLU) and layers:
                    layers[-1] = (*layers[-1][:2], True)
                elif not isinstance(module, nn.Dropout):  # identity in eval mode
                    return None
            self._layers, self._layers_version = layers, version
        return self._layers

    def predict_m(self, rows: np.ndarray) -> np.ndarray:
        return np.maximum(np.exp(self.predict_log(rows)) - RPE_FLOOR_M, 0.0)

    def save(self, path: str | Path) -> None:
        torch.save(
            {
                "format": FORMAT_VERSION,
                "state_dict": self.network.state_dict(),
                "settings": asdict(self.settings),
                "schema": self.schema.to_json(),
                "mean": torch.from_numpy(self.mean),
                "std": torch.from_numpy(self.std),
                "report": self.report,
            },
            Path(path),
        )

    @classmethod
    def load(cls, path: str | Path, schema: FeatureSchema | None = None) -> ErrorModel:
        """The model in ``path``; with ``schema``, ``FeatureSchemaError`` unless it is the model's."""
        try:
            data = torch.load(Path(path), map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
            raise ModelError(f"cannot read the selector model {path}: {exc}") from exc
        if not isinstance(data, dict) or data.get("format") != FORMAT_VERSION:
            raise ModelError(f"{path} is not a selector model of format {FORMAT_VERSION}")
        stored = FeatureSchema.from_json(data["schema"])
        if schema is not None:
            schema.check(data["schema"])
        settings = TrainSettings(**data["settings"])
        network = _network(settings.kind, stored.size, len(stored.engines), settings)
        network.load_state_dict(data["state_dict"])
        return cls(network, stored, settings, data["mean"].numpy(), data["std"].numpy(), data.get("report"))


def find_model(path: str | Path, engines: tuple[str, ...]) -> ErrorModel:
    """The model at ``path``, or, if ``path`` is a directory, the one of its ``*.pt`` models over ``engines``
    (in any order).

    A directory holds one model per engine set (the images ship one for each standard set), so one
    setting serves every device whatever engines it registered with. ``ModelError`` if none fits.
    """
    path = Path(path)
    if not path.is_dir():
        return ErrorModel.load(path)
    if not engines:
        raise ModelError(f"the selector model directory {path} needs the device's engines (ARCOORD_ENGINES)")
    seen = []
    for candidate in sorted(path.glob("*.pt")):
        try:
            model = ErrorModel.load(candidate)
        except ModelError:
            seen.append(f"{candidate.name} (unreadable)")
            continue
        if set(model.engines) == set(engines):  # the model's own order is what it reads
            return model
        seen.append(f"{candidate.name} ({','.join(model.engines)})")
    raise ModelError(
        f"no selector model in {path} reads {','.join(engines)}; there: {'; '.join(seen) or 'no .pt files'}"
    )


def find_shipped_model(engines: tuple[str, ...]) -> tuple[ErrorModel, Path]:
    """The shipped model over ``engines`` and the directory it ships in; ``ModelError`` where none does."""
    shipped = shipped_models_dir()
    if shipped is None:
        raise ModelError("no shipped selector models here")
    return find_model(shipped, engines), shipped
