"""Training the selector's error model: masked Huber loss, Adam, early stopping on a validation sequence.

Used by ``arcoord selector train`` only (the runtime loads a trained ``ErrorModel`` and never trains).
"""

from __future__ import annotations

import copy
import logging

import numpy as np
import torch
from torch import nn

from arcoord.selector.features import FeatureSchema
from arcoord.selector.model import RPE_FLOOR_M, ErrorModel, ModelError, TrainSettings, _network

log = logging.getLogger(__name__)


def _masked_huber(pred: torch.Tensor, target: torch.Tensor, delta: float) -> torch.Tensor:
    known = torch.isfinite(target)
    if not bool(known.any()):
        return pred.sum() * 0.0
    return nn.functional.huber_loss(pred[known], target[known], delta=delta)


def _epoch(net, optimiser, xt, yt, xv, yv, s: TrainSettings, generator) -> float:
    """One pass over the training set in shuffled batches; the validation loss after it."""
    net.train()
    order = torch.randperm(len(xt), generator=generator)
    for start in range(0, len(order), s.batch_size):
        batch = order[start : start + s.batch_size]
        optimiser.zero_grad()
        loss = _masked_huber(net(xt[batch]), yt[batch], s.huber_delta)
        loss.backward()
        optimiser.step()
    net.eval()
    with torch.no_grad():
        return float(_masked_huber(net(xv), yv, s.huber_delta))


def train_model(
    schema: FeatureSchema,
    x_train: np.ndarray,
    y_train_m: np.ndarray,
    x_val: np.ndarray,
    y_val_m: np.ndarray,
    settings: TrainSettings = TrainSettings(),
    progress: bool = True,
) -> ErrorModel:
    """Train on rows (or LSTM sequences) and per-engine RPE targets (m, NaN: unknown); early stopping on
    the validation loss (the best epoch's weights are kept)."""
    from rich.progress import Progress  # the CLI's dependency: the runtime never trains

    s = settings
    if x_train.shape[-1] != schema.size or y_train_m.shape[-1] != len(schema.engines):
        raise ModelError(f"rows of {x_train.shape[-1]} features / {y_train_m.shape[-1]} targets for a schema of "
                         f"{schema.size} / {len(schema.engines)}")  # fmt: skip
    if not np.isfinite(y_train_m).any() or not np.isfinite(y_val_m).any():
        raise ModelError("no scored frames to train or validate on")
    torch.manual_seed(s.seed)
    flat = x_train.reshape(-1, schema.size)
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    std = np.where(std > 1e-6, std, 1.0)
    model = ErrorModel(_network(s.kind, schema.size, len(schema.engines), s), schema, s, mean, std)
    net = model.network
    optimiser = torch.optim.Adam(net.parameters(), lr=s.learning_rate, weight_decay=s.weight_decay)
    xt, xv = model._inputs(x_train), model._inputs(x_val)
    yt = torch.from_numpy(np.log(np.asarray(y_train_m, np.float32) + RPE_FLOOR_M))
    yv = torch.from_numpy(np.log(np.asarray(y_val_m, np.float32) + RPE_FLOOR_M))
    generator = torch.Generator().manual_seed(s.seed)
    best, best_state, since_best, history = np.inf, None, 0, []
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"training {s.kind}", total=s.max_epochs)
        for _ in range(s.max_epochs):
            val = _epoch(net, optimiser, xt, yt, xv, yv, s, generator)
            history.append(val)
            if val < best - 1e-5:
                best, best_state, since_best = val, copy.deepcopy(net.state_dict()), 0
            else:
                since_best += 1
            bar.update(task, advance=1, description=f"training {s.kind}: validation loss {val:.4f} (best {best:.4f})")
            if since_best >= s.patience:
                break
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    model.report = {"epochs": len(history), "best_epoch": int(np.argmin(history)) + 1, "val_loss": best,
                    "val_history": [round(v, 5) for v in history]}  # fmt: skip
    log.info("trained %s: %d epochs, best validation loss %.4f at epoch %d", s.kind, len(history), best,
             model.report["best_epoch"])  # fmt: skip
    return model
