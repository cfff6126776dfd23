"""Fixtures of the selector tests: a small error model trained on rows where blur decides between two engines."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def blur_model(tmp_path_factory):
    """(path, model): engine "a" errs 2 mm on sharp frames (blur metric 1000) and 2 cm on blurred ones (100);
    engine "b" 1 cm on both; the phone at rest. Trained for real (a small MLP), from rows the FeatureBuilder makes."""
    from arcoord.selector.features import EngineSample, FeatureBuilder, FeatureSchema
    from arcoord.selector.model import TrainSettings
    from arcoord.selector.training import train_model

    schema = FeatureSchema(("a", "b"))
    rng = np.random.default_rng(0)
    tracking = EngineSample("TRACKING", True, 0, 200, 150, 0.8, 5.0)
    rows, targets = [], []
    for k in range(1200):
        if k % 60 == 0:  # recordings of 2 s, as the tests run them
            builder = FeatureBuilder(schema)
        sharp = rng.random() < 0.5
        blur = 1000.0 if sharp else 100.0
        t_ns = k * 33_333_333
        imu_ns = t_ns - np.arange(5, dtype=np.int64)[::-1] * 5_000_000  # a phone at rest: gravity and noise
        builder.add_imu(imu_ns, rng.normal(0, 0.01, (5, 3)), [0.0, 0.0, 9.81] + rng.normal(0, 0.05, (5, 3)))
        rows.append(builder.row(t_ns, blur * rng.uniform(0.8, 1.2), {"a": tracking, "b": tracking}))
        targets.append([0.002 if sharp else 0.02, 0.01])
    x, y = np.array(rows, np.float32), np.array(targets, np.float32)
    model = train_model(schema, x[:1000], y[:1000], x[1000:], y[1000:],
                        TrainSettings(hidden=32, learning_rate=3e-3, weight_decay=0.0, max_epochs=150, patience=20),
                        progress=False)  # fmt: skip
    path = tmp_path_factory.mktemp("selector-model") / "blur.pt"
    model.save(path)
    return path, model
