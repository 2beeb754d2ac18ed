"""The CV row on the 5 shared real nuScenes-mini scenes equals a constant-velocity prediction computed here from
the raw ScenarioNet pickles, with filterpy's own KalmanFilter object and plain loops, on the same samples.

Nothing of mtpp's processing is reused on the independent side: not the source, the smoother matrices, the
frame, the baselines or the metrics; only the sample keys (scene, instance, keyframe) that were scored."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from mtpp.compare import score_predictions
from mtpp.data.datamodule import MTPPDataModule
from mtpp.predictions import baseline_predictions

DATA = Path(__file__).parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="shared ScenarioNet scenes not found")
DT, STEPS = 0.5, 12
Q_STD, R_STD = 2.0, 0.1  # the documented defaults of data.process.smoothing_kwargs


def raw_keyframes() -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """{(scenario id, track id): (xy (T, 2), valid (T,))} at 2 Hz, straight from the pickles (10 Hz, every 5th)."""
    out = {}
    for path in sorted(DATA.glob("*.pkl")):
        with path.open("rb") as f:
            d = pickle.load(f)
        for tid, tr in d["tracks"].items():
            st = tr["state"]
            out[(d["metadata"]["scenario_id"], tid)] = (
                np.asarray(st["position"])[::5, :2].astype(float),
                np.asarray(st["valid"])[::5].astype(bool),
            )
    return out


def filterpy_estimate(z: np.ndarray) -> np.ndarray:
    """Forward-filtered positions of z (n, 2), all observed, with a freshly configured filterpy filter."""
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F = np.array([[1, 0, DT, 0], [0, 1, 0, DT], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    kf.H = np.eye(2, 4)
    kf.R = np.eye(2) * R_STD**2
    kf.Q = Q_discrete_white_noise(dim=2, dt=DT, var=Q_STD**2, block_size=2, order_by_dim=False)
    if len(z) == 1:
        return z.copy()
    kf.x = np.r_[z[0], (z[1] - z[0]) / DT][:, None]
    r = R_STD**2
    kf.P = np.kron(np.array([[r, -r / DT], [-r / DT, 2 * r / DT**2]]), np.eye(2))
    est = [z[0]]
    for zk in z[1:]:
        kf.predict()
        kf.update(zk)
        est.append(kf.x[:2, 0].copy())
    return np.array(est)


def independent_cv(keys, raw, smoothing: str) -> dict[str, float]:
    ade = {h: [] for h in range(1, 7)}
    fde = {h: [] for h in range(1, 7)}
    for scene, inst, t in keys:
        xy, valid = raw[(scene, inst)]
        a = t
        while a > 0 and valid[a - 1]:
            a -= 1  # start of the observed run that contains t
        past = xy[a : t + 1] if smoothing == "none" else filterpy_estimate(xy[a : t + 1])
        v = past[-1] - past[-2]
        for h in range(1, 7):
            errs = [np.hypot(*(past[-1] + k * v - xy[t + k])) for k in range(1, 2 * h + 1)]  # raw targets
            ade[h].append(sum(errs) / len(errs))
            fde[h].append(errs[-1])
    return {
        **{f"ADE_{h}s": float(np.mean(v)) for h, v in ade.items()},
        **{f"FDE_{h}s": float(np.mean(v)) for h, v in fde.items()},
    }


@pytest.mark.parametrize("smoothing", ["filter", "none"])
def test_cv_row_equals_independent_computation(smoothing, tmp_path):
    dm = MTPPDataModule(
        source={"_target_": "mtpp.sources.scenarionet.ScenarioNetSource", "root": str(DATA)},
        process={"smoothing": smoothing, "raster_size": 0},
        split={"ratios": [0, 0, 1]},
        cache_dir=str(tmp_path),
        process_workers=1,
        eval_batch_size=256,
    )
    dm.prepare_data()
    dm.setup("test")
    pred = baseline_predictions("cv", dm.cache, dm.rows["test"])
    ours = score_predictions(dm, "test", {"CV": pred})["CV"]
    keys = list(zip(pred["scene"].tolist(), pred["instance"].tolist(), pred["keyframe"].tolist()))
    assert len(keys) == ours["test/samples"] > 500
    theirs = independent_cv(keys, raw_keyframes(), smoothing)
    for k, v in theirs.items():
        assert ours[f"test/{k}"] == pytest.approx(v, abs=1e-4), k
