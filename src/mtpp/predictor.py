"""Online inference: world-coordinate histories + a lane map -> 3 world-coordinate paths per agent, with the
same lane processing, frame and features as training (mtpp.data.samples / mtpp.data.dataset).

    predictor = Predictor.from_checkpoint("last.ckpt")      # with the processing saved in the checkpoint
    predictor.set_map(centerlines, successors, drivable)     # LaneIndex (+ raster) built once per map
    out = predictor.predict({"car-1": history_xy})           # {agent id: Prediction}
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mtpp.checkpoints import check_trained_processing, load_module
from mtpp.data.dataset import motion_features
from mtpp.data.lane_index import LaneIndex
from mtpp.data.raster import SceneRaster
from mtpp.data.samples import ProcessConfig, frame_inputs, frame_to_world, sample_inputs
from mtpp.data.smoothing import input_positions
from mtpp.domain import NUSC_DT
from mtpp.errors import ConfigError, DataError
from mtpp.models.module import MTPPModule
from mtpp.models.network import MTPPNet

HISTORY_NOT_FINITE = "history_not_finite"  # a drop reason besides the lane-processing ones
HISTORY_TOO_SHORT = "history_too_short"
log = logging.getLogger("mtpp.predictor")
_EXPORT_MIN_BATCH = 2  # torch.export specialises a dynamic dimension of size 1, so batches of 1 are padded


@dataclass(frozen=True, eq=False)
class Prediction:
    """One agent's result, world coordinates. Dropped agents have None arrays and a `reason`."""

    paths: np.ndarray | None  # (K, T, 2) float64 world m, K = 3 paths, T = 12 steps (6 s)
    probs: np.ndarray | None  # (K,) float probability of each path (0 for a padded lane)
    lanes: np.ndarray | None  # (3, P, 2) float64 world m, the selected left/middle/right lanes; NaN where padded
    lane_mask: np.ndarray | None  # (3,) bool, True where the lane exists
    reason: str | None = None  # why the agent was dropped ("off_lane", ...); None if predicted

    @property
    def dropped(self) -> bool:
        return self.reason is not None


def check_history(xy, agent: str | None = None) -> np.ndarray:
    """An agent's history as (N, 2) float64 world xy; DataError for any other shape (xyz, transposed, flat),
    never a silent reshape."""
    name = f"histories[{agent!r}]" if agent is not None else "history"
    try:
        a = np.asarray(xy, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DataError(f"{name}: not an array of numbers ({e})") from None
    if a.ndim != 2 or a.shape[1] != 2:
        hint = (
            " (transposed? pass xy.T)"
            if a.ndim == 2 and a.shape[0] == 2
            else " (xyz? pass xy[:, :2])"
            if a.ndim == 2 and a.shape[1] == 3
            else ""
        )
        raise DataError(f"{name}: must have shape (N, 2), x and y in metres, oldest first; got {a.shape}{hint}")
    return a


class PredictorMap:
    """The map side of the processing, built once: LaneIndex of the centrelines and, for model=map, the
    drivable raster (grid over `raster_bounds`, default the drivable area's bounds)."""

    def __init__(
        self,
        centerlines: Mapping[str, np.ndarray],
        successors: Mapping[str, Sequence[str]] | None,
        drivable: object | None,
        cfg: ProcessConfig,
        need_raster: bool,
        raster_bounds: tuple[float, float, float, float] | None = None,
        lane_polygons: Mapping[str, object] | None = None,
    ) -> None:
        self.index = LaneIndex(centerlines, successors, spacing=cfg.spacing, polygons=lane_polygons)
        self.raster: SceneRaster | None = None
        if need_raster:
            if drivable is None and raster_bounds is None:
                raise ConfigError("model map_encoder=map needs the drivable area: pass drivable= to set_map")
            self.raster = SceneRaster(drivable, raster_bounds, cfg.raster_resolution)


class ExportableNet(nn.Module):
    """MTPPNet inference returning plain tensors (paths, probs), the signature that is exported."""

    def __init__(self, net: MTPPNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, features, lanes, lane_mask, raster):
        out = self.net(features, lanes, lane_mask, raster)
        return out.paths, out.probs


class Predictor:
    """Batched, no-grad, eval-mode inference with the key/value-cached rollout (`incremental=False`: naive)."""

    def __init__(
        self,
        module: MTPPModule,
        process: ProcessConfig | Mapping | None = None,
        *,
        device: str | torch.device = "cpu",
        dt: float = NUSC_DT,
        incremental: bool = True,
        **process_kwargs,
    ) -> None:
        """The processing is the checkpoint's (`module.hparams.process`); `process` (a ProcessConfig, or a dict of
        some of its fields) and keyword arguments override fields of it that do not change the model's inputs
        (on_lane_distance, ...). Overriding one that does (mtpp.checkpoints.INPUT_KEYS) is a ConfigError."""
        hp = module.hparams
        trained = hp.get("process")
        base = ProcessConfig(**trained) if trained is not None else ProcessConfig()
        cfg = process if isinstance(process, ProcessConfig) else replace(base, **dict(process or {}))
        self.cfg = replace(cfg, **process_kwargs) if process_kwargs else cfg
        if trained is None:
            log.warning(
                "the checkpoint records no processing config (saved before checkpoints carried one): "
                "feeding it data processed with %s",
                self.cfg.to_dict(),
            )
        check_trained_processing(hp, self.cfg.to_dict(), "the checkpoint")
        self.device, self.dt = torch.device(device), float(dt)
        self.module = module.to(self.device).eval()
        self.net: MTPPNet = self.module.net
        self.net.incremental = incremental
        self.need_raster = hp["map_encoder"] == "map"
        self.map: PredictorMap | None = None
        self._program: nn.Module | None = None  # a loaded torch.export program, if any

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        process: ProcessConfig | Mapping | None = None,
        **kwargs,
    ) -> Predictor:
        """Load an MTPPModule checkpoint with the processing it was trained on (saved in it); `process` and
        keyword arguments (ProcessConfig field names, plus device/dt/incremental) as in `Predictor(...)`. A missing,
        truncated or foreign file is a one-line DataError naming it."""
        module = load_module(path, key=None, map_location=torch.device(device))
        return cls(module, process, device=device, **kwargs)

    # ---- map ----
    def set_map(
        self,
        centerlines: Mapping[str, np.ndarray],
        successors: Mapping[str, Sequence[str]] | None = None,
        drivable: object | None = None,
        raster_bounds: tuple[float, float, float, float] | None = None,
        lane_polygons: Mapping[str, object] | None = None,
    ) -> PredictorMap:
        """Build (once) the lane index and raster that later `predict(histories)` calls use; `lane_polygons`
        (id -> shapely polygon, as `LaneGraph.polygons`) join the on-lane test of data.process.on_lane=region."""
        self.map = PredictorMap(
            centerlines, successors, drivable, self.cfg, self.need_raster, raster_bounds, lane_polygons
        )
        self._map_key = id(centerlines)
        return self.map

    # ---- processing (the same steps as mtpp.data.samples.process_scene + SampleDataset) ----
    def _sample(self, xy: np.ndarray, heading: float = float("nan")) -> tuple[dict | None, str | None]:
        cfg, H = self.cfg, self.cfg.history_steps
        xy = check_history(xy)
        if len(xy) < H + 1:
            return None, HISTORY_TOO_SHORT
        finite = np.isfinite(xy).all(1)
        if not finite[-(H + 1) :].all():
            return None, HISTORY_NOT_FINITE
        xy = input_positions(xy, finite, self.dt, cfg.smoothing, **cfg.smoothing_kwargs)
        s, reason = sample_inputs(xy, np.full(len(xy), heading), self.map.index, cfg, self.dt)
        if s is None:
            return None, reason
        hist, lanes = frame_inputs(s)  # (H+1, 2), (3, P, 2), as the cache stores them
        return {
            "hist": hist.astype(np.float32),
            "lanes": lanes.astype(np.float32),
            "mask": s.selection.mask,
            "pos": s.position,
            "rot": s.rotation,
            "world_lanes": s.selection.points,
        }, None

    def prepare(
        self, histories: Mapping[str, np.ndarray], headings: Mapping[str, float] | None = None
    ) -> tuple[list[str], dict, dict[str, str]]:
        """(kept ids, model inputs as tensors + origins/rotations, {dropped id: reason})."""
        if self.map is None:
            raise ConfigError("call Predictor.set_map(centerlines, successors, drivable) before predict")
        kept, rows, dropped = [], [], {}
        for agent, xy in histories.items():
            s, reason = self._sample(xy, float((headings or {}).get(agent, np.nan)))
            if s is None:
                dropped[agent] = reason
            else:
                kept.append(agent)
                rows.append(s)
        if not rows:
            return kept, {}, dropped
        hist = np.stack([r["hist"] for r in rows])  # (B, H+1, 2) float32
        feats = np.stack([motion_features(h, self.dt) for h in hist]).astype(np.float32)  # (B, H+1, 6)
        origin = np.stack([r["pos"] for r in rows])  # (B, 2) float64
        rot = np.array([r["rot"] for r in rows])  # (B,) float64
        R = self.cfg.raster_size
        if self.map.raster is not None:
            patches = self.map.raster.patches(origin, rot, size=R, extent_m=self.cfg.raster_extent)  # (B, R, R)
        else:
            patches = np.zeros((len(rows), R, R), np.uint8)
        inputs = {
            "features": torch.from_numpy(feats),
            "lanes": torch.from_numpy(np.stack([r["lanes"] for r in rows])),  # (B, 3, P, 2)
            "lane_mask": torch.from_numpy(np.stack([r["mask"] for r in rows])),  # (B, 3)
            "raster": torch.from_numpy(patches.astype(np.float32))[:, None],  # (B, 1, R, R)
            "origin": origin,
            "rotation": rot,
            "world_lanes": [r["world_lanes"] for r in rows],
        }
        return kept, inputs, dropped

    # ---- model ----
    @torch.no_grad()
    def run(
        self, features: torch.Tensor, lanes: torch.Tensor, lane_mask: torch.Tensor, raster: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame-coordinate (paths (B, K, T, 2), probs (B, K)) from the network or the exported program."""
        args = [t.to(self.device) for t in (features, lanes, lane_mask, raster)]
        if self._program is None:
            out = self.net(*args)
            return out.paths, out.probs
        b = args[0].shape[0]
        if b < _EXPORT_MIN_BATCH:
            args = [torch.cat([a] + [a[-1:]] * (_EXPORT_MIN_BATCH - b)) for a in args]
        paths, probs = self._program(*args)
        return paths[:b], probs[:b]

    def predict(
        self,
        histories: Mapping[str, np.ndarray],
        centerlines: Mapping[str, np.ndarray] | None = None,
        successors: Mapping[str, Sequence[str]] | None = None,
        drivable: object | None = None,
        headings: Mapping[str, float] | None = None,
    ) -> dict[str, Prediction]:
        """histories: {agent id: (>= H+1, 2) world xy, oldest first, last = now}; pass the agent's whole observed
        past: with the default causal filter (`smoothing: filter`) the estimate at now depends on all of it, as
        in training, where the filter starts at the track's first annotation. headings: optional
        {agent id: current heading (rad)}, used like the annotated heading in training for stopped agents
        (without one, a stopped agent's lanes are not direction-filtered). Passing `centerlines`
        (re)builds the map only when it is a different object than last time (keyed by id)."""
        if not isinstance(histories, Mapping):
            raise DataError(f"histories must be a mapping {{agent id: (N, 2) xy}}, got a {type(histories).__name__}")
        for agent, xy in histories.items():
            check_history(xy, agent)
        for agent, h in (headings or {}).items():
            if np.ndim(h) != 0:
                raise DataError(f"headings[{agent!r}]: must be one number (rad), got shape {np.shape(h)}")
        if centerlines is not None and (self.map is None or id(centerlines) != getattr(self, "_map_key", None)):
            self.set_map(centerlines, successors, drivable)
        kept, x, dropped = self.prepare(histories, headings)
        result = {a: Prediction(None, None, None, None, r) for a, r in dropped.items()}
        if kept:
            paths, probs = self.run(x["features"], x["lanes"], x["lane_mask"], x["raster"])
            paths = paths.double().cpu().numpy()  # (B, K, T, 2) frame
            probs = probs.cpu().numpy()
            world = frame_to_world(paths, x["origin"], x["rotation"])  # (B, K, T, 2)
            mask = x["lane_mask"].numpy()
            for i, a in enumerate(kept):
                lanes = np.where(mask[i][:, None, None], x["world_lanes"][i], np.nan)
                result[a] = Prediction(world[i], probs[i], lanes, mask[i].copy())
        return {a: result[a] for a in histories}  # the caller's order

    # ---- export ----
    def export(self, path: str | Path | None = None, example_batch: int = 8):
        """torch.export the inference network (cached rollout unrolled) with a dynamic batch dimension;
        save it to `path` (.pt2) if given, and use it for later `predict` calls. Returns the program. A network
        that shrinks toward LANE_CV (model.lane_prior, a band chose it) computes that path with shapely, outside
        torch: it is refused in one line."""
        weight = getattr(self.net.residual, "lane_weight", None)
        if weight is not None and bool(weight.any()):
            raise ConfigError(
                "Predictor.export: this network's model.lane_prior path (LANE_CV, computed with shapely) cannot be "
                "exported; use Predictor.predict, or a model trained with model.lane_prior=false"
            )
        self.net.incremental = True
        model = ExportableNet(self.net).eval()
        P, R = self.cfg.points_ahead + 1, self.cfg.raster_size
        g = torch.Generator().manual_seed(0)
        b = max(example_batch, _EXPORT_MIN_BATCH + 1)
        args = (
            torch.randn(b, self.cfg.history_steps + 1, 6, generator=g),
            torch.randn(b, 3, P, 2, generator=g).cumsum(2),
            torch.ones(b, 3, dtype=torch.bool),
            torch.zeros(b, 1, R, R),
        )
        args = tuple(a.to(self.device) for a in args)
        batch = torch.export.Dim("batch", min=_EXPORT_MIN_BATCH, max=4096)
        with torch.no_grad():
            program = torch.export.export(model, args, dynamic_shapes=tuple({0: batch} for _ in args))
        if path is not None:
            torch.export.save(program, str(path))
        self._program = program.module()
        return program

    def load_exported(self, path: str | Path) -> None:
        """Use a program saved by `export` for the network part of `predict`; a DataError naming the file for a
        missing, truncated or foreign one."""
        p = Path(path)
        if not p.is_file():
            what = "is a folder, not a program" if p.is_dir() else "no such file (a program"
            raise DataError(f"{p}: {what} saved by Predictor.export{'' if p.is_dir() else ')'}")
        quiet = logging.getLogger("torch.export")  # torch logs its own traceback before raising
        level = quiet.level
        quiet.setLevel(logging.CRITICAL)
        try:
            program = torch.export.load(str(p))
        except Exception as e:  # BadZipFile, the zip reader's RuntimeError, unpickling errors
            first = (str(e).strip().splitlines() or [""])[0].split(". Please check the warnings")[0]
            raise DataError(
                f"{p}: not a program saved by Predictor.export, truncated or of another format "
                f"({type(e).__name__}: {first[:200]})"
            ) from None
        finally:
            quiet.setLevel(level)
        self._program = program.module()

    def use_eager(self, incremental: bool = True) -> None:
        """Drop any exported program; run the eager network with the cached (or naive) rollout."""
        self._program, self.net.incremental = None, incremental


__all__ = ["Predictor", "PredictorMap", "Prediction", "HISTORY_NOT_FINITE", "HISTORY_TOO_SHORT"]
