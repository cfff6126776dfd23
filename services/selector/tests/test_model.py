"""The selector's error model: it learns which engine errs more, the recurrent variant sees the past,
a saved model comes back the same and refuses another schema."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from arcoord.selector.features import FeatureSchema, FeatureSchemaError
from arcoord.selector.model import ErrorModel, ModelError, TrainSettings, sequences
from arcoord.selector.training import train_model

SCHEMA = FeatureSchema(("a", "b"))
FAST = TrainSettings(hidden=64, learning_rate=1e-3, weight_decay=1e-4, max_epochs=80, patience=8)


def synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows whose first two features set each engine's error (m), a tenth of the targets unknown."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, SCHEMA.size)).astype(np.float32)
    y = np.column_stack([np.exp(0.8 * x[:, 0] - 4.0), np.exp(-0.8 * x[:, 0] + 0.6 * x[:, 1] - 4.0)])
    y *= np.exp(rng.normal(scale=0.1, size=y.shape))
    y[rng.random(y.shape) < 0.1] = np.nan
    return x, y


def test_the_mlp_ranks_and_picks_the_better_engine_on_unseen_rows():
    x, y = synthetic(3000, 0)
    xv, yv = synthetic(800, 1)
    model = train_model(SCHEMA, x, y, xv, yv, FAST, progress=False)
    xt, yt = synthetic(1000, 2)
    pred = model.predict_m(xt)
    assert pred.shape == (1000, 2) and (pred >= 0).all()
    for e in range(2):
        known = np.isfinite(yt[:, e])
        assert spearmanr(pred[known, e], yt[known, e]).statistic > 0.85
    both = np.isfinite(yt).all(axis=1)
    picked_right = np.argmin(pred[both], axis=1) == np.argmin(yt[both], axis=1)
    assert picked_right.mean() > 0.85
    assert model.report["epochs"] >= model.report["best_epoch"] >= 1


def test_the_lstm_sees_what_happened_frames_ago_and_the_mlp_cannot():
    rng = np.random.default_rng(3)
    n = 3000
    x = rng.normal(size=(n, SCHEMA.size)).astype(np.float32)
    past = np.roll(x[:, 0], 3)  # the error follows what the first feature was three frames before
    y = np.column_stack([np.exp(past - 4.0), np.exp(-past - 4.0)])
    starts = np.zeros(n, bool)
    starts[[0, 1500]] = True
    seqs = sequences(x, 6, starts)
    assert seqs.shape == (n, 6, SCHEMA.size)
    np.testing.assert_array_equal(seqs[1500, :-1], np.repeat(x[1500:1501], 5, axis=0))  # no window across a start
    np.testing.assert_array_equal(seqs[10, 2], x[7])
    train, val = slice(0, 2400), slice(2400, n)
    lstm = train_model(
        SCHEMA,
        seqs[train],
        y[train],
        seqs[val],
        y[val],
        TrainSettings(
            kind="lstm",
            hidden=32,
            dropout=0.0,
            learning_rate=3e-3,
            weight_decay=0.0,
            batch_size=64,
            max_epochs=150,
            patience=40,
            sequence_frames=6,
        ),
        progress=False,
    )  # fmt: skip (it plateaus for some epochs before it finds the lag)
    mlp = train_model(SCHEMA, x[train], y[train], x[val], y[val], FAST, progress=False)
    rho_lstm = spearmanr(lstm.predict_m(seqs[val])[:, 0], y[val, 0]).statistic
    rho_mlp = spearmanr(mlp.predict_m(x[val])[:, 0], y[val, 0]).statistic
    assert rho_lstm > 0.7 and abs(rho_mlp) < 0.2


def test_a_saved_model_predicts_the_same_and_keeps_its_schema(tmp_path):
    x, y = synthetic(600, 4)
    model = train_model(SCHEMA, x[:500], y[:500], x[500:], y[500:],
                        TrainSettings(hidden=16, max_epochs=3, patience=3), progress=False)  # fmt: skip
    path = tmp_path / "selector.pt"
    model.save(path)
    loaded = ErrorModel.load(path, SCHEMA)
    np.testing.assert_allclose(loaded.predict_log(x[:50]), model.predict_log(x[:50]), rtol=1e-6)
    assert loaded.settings == model.settings and loaded.engines == ("a", "b")
    with pytest.raises(FeatureSchemaError):
        ErrorModel.load(path, FeatureSchema(("b", "a")))
    path.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot read"):
        ErrorModel.load(path)


def test_the_numpy_mlp_answers_as_torch_does_and_follows_changed_weights():
    import torch

    x, y = synthetic(600, 5)
    model = train_model(SCHEMA, x[:500], y[:500], x[500:], y[500:],
                        TrainSettings(hidden=32, max_epochs=3, patience=3), progress=False)  # fmt: skip

    def by_torch():
        with torch.no_grad():
            return model.network(model._inputs(x[:50])).numpy()

    assert model._numpy_layers() is not None  # the numpy path is the one taken
    np.testing.assert_allclose(model.predict_log(x[:50]), by_torch(), rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # weights changed in place (as an optimiser step or load_state_dict does)
        for p in model.network.parameters():
            p.mul_(1.5)
    np.testing.assert_allclose(model.predict_log(x[:50]), by_torch(), rtol=1e-5, atol=1e-5)
    model.network.train()  # training mode (dropout active): torch's own forward
    assert model._numpy_layers() is None
    model.network.eval()


def test_training_data_of_the_wrong_shape_is_refused():
    x, y = synthetic(100, 5)
    with pytest.raises(ModelError, match="features"):
        train_model(SCHEMA, x[:, :-1], y, x[:, :-1], y, FAST, progress=False)
    with pytest.raises(ModelError, match="no scored frames"):
        train_model(SCHEMA, x, np.full_like(y, np.nan), x, y, FAST, progress=False)


def test_a_model_directory_gives_each_engine_set_its_model(tmp_path, blur_model):
    """ARCOORD_SELECTOR_MODEL may name a directory (the images ship one model per standard engine set)."""
    import shutil

    from arcoord.selector.model import find_model

    path, model = blur_model
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(path, folder / "a+b.pt")
    assert find_model(folder, ("a", "b")).engines == ("a", "b")
    assert find_model(folder, ("b", "a")).engines == ("a", "b")  # any order: the model reads its own
    assert find_model(path, ()).engines == ("a", "b")  # a file is the model, whatever the engines
    with pytest.raises(ModelError, match=r"no selector model in .* reads vio; there: a\+b\.pt \(a,b\)"):
        find_model(folder, ("vio",))
    with pytest.raises(ModelError, match="needs the device's engines"):
        find_model(folder, ())
    (folder / "0-broken.pt").write_bytes(b"not a model")  # skipped, and named when nothing fits
    assert find_model(folder, ("a", "b")).engines == ("a", "b")
    with pytest.raises(ModelError, match="0-broken.pt .unreadable"):
        find_model(folder, ("vio",))
