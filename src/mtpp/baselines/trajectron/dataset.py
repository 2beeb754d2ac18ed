"""MTPP's samples as Trajectron++ batch elements: one item per (scene, instance, keyframe) key, not per node-timestep.

`SampleIndex` converts the scenes holding the samples (every vehicle becomes a node, so every sample keeps all its
neighbours), finds each sample's node and builds the package's own batch element with `get_node_timestep_data`
(history, neighbours, edge masks), then replaces its future by the sample's target: MTPP's cache future (raw
annotations by default), in the scene's local frame. `TrajectronDataset` is the torch Dataset over such an index,
with the official 15° rotation augmentation drawn per (seed, epoch, item) so that a resumed run sees the same batches.
The official node frequency multiplier (curvature-based, `node_freq_mult_train`) is an option, off by default.
With `use_map_encoding` (int_ee_me) every scene gets its map raster (`scene_map`), and each element carries the
package's map tuple, which `collate` crops around the agent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mtpp.baselines.trajectron.config import AUGMENT_ANGLES_DEG
from mtpp.baselines.trajectron.convert import CurvatureCounter, SceneArrays, scene_arrays, to_environment
from mtpp.baselines.trajectron.scene_map import geometric_map, rasterize
from mtpp.baselines.trajectron.shared_samples import SampleSet, SplitSamples
from mtpp.errors import DataError


@dataclass
class Item:
    scene: int  # index into env.scenes
    t: int  # current keyframe
    node: object  # Trajectron++ Node (of the unrotated scene)
    target: np.ndarray  # (T, 2) float64 scene-local target
    key: tuple  # (scene name, instance, keyframe)


def node_positions(sa: SceneArrays) -> np.ndarray:
    """(N, 2) scene-local positions of every node row (the extent the map raster must cover)."""
    return np.concatenate([na.data[:, :2] for na in sa.nodes]) if sa.nodes else np.zeros((0, 2))


def _rotate(xy: np.ndarray, alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return xy @ np.array([[c, s], [-s, c]])  # CCW by alpha, as convert._rotate


class SampleIndex:
    """The Trajectron++ environment of the scenes holding `samples`, and one `Item` per sample key."""

    def __init__(
        self,
        tt,
        sample_set: SampleSet,
        samples: SplitSamples,
        hyperparams: dict,
        *,
        augment: bool = False,
        node_freq_mult: bool = False,
    ):
        self.tt, self.hp = tt, hyperparams
        counter = CurvatureCounter() if node_freq_mult else None
        scenes = sample_set.scenes_of(samples)
        arrays = [
            scene_arrays(
                s, smoothing=sample_set.smoothing, smoothing_kwargs=sample_set.smoothing_kwargs, counter=counter
            )
            for s in scenes
        ]
        maps = None
        if hyperparams["use_map_encoding"]:
            maps = [geometric_map(tt, rasterize(s, sa.offset, node_positions(sa))) for s, sa in zip(scenes, arrays)]
        self.env = to_environment(tt, arrays, hyperparams, augment=augment, maps=maps)
        for scene in self.env.scenes:
            for aug in getattr(scene, "augmented", None) or []:  # rotations keep distances: share the graph
                aug.temporal_scene_graph = scene.temporal_scene_graph
        self.node_type = self.env.NodeType.VEHICLE
        self.edge_types = [e for e in self.env.get_edge_types() if e[0] is self.node_type]
        by_name = {s.name: i for i, s in enumerate(self.env.scenes)}
        nodes: dict[tuple[str, str], list] = {}
        for scene in self.env.scenes:
            for node in scene.nodes:
                nodes.setdefault((scene.name, node.instance), []).append(node)
        ht, ft = hyperparams["maximum_history_length"], hyperparams["prediction_horizon"]
        if samples.future.shape[1] < ft:
            raise DataError(f"Trajectron++ predicts {ft} steps, the samples' targets have {samples.future.shape[1]}")
        self.items: list[Item] = []
        for key, fut in zip(samples.keys, samples.future):
            name, inst, t = key
            si = by_name[name]
            node = next(
                (
                    n
                    for n in nodes.get((name, inst), ())
                    if n.first_timestep <= t - min(ht, sample_set.history_steps) and t + ft <= n.last_timestep
                ),
                None,
            )
            if node is None:
                raise DataError(f"sample {key}: no Trajectron++ node of that vehicle spans its history and future")
            local = np.asarray(fut[:ft], np.float64) - self.env.scenes[si].offset
            self.items += [Item(si, int(t), node, local, key)] * (node.frequency_multiplier if node_freq_mult else 1)

    def __len__(self) -> int:
        return len(self.items)

    def element(self, i: int, rotation: int | None = None):
        """The package's batch element of item i, optionally in rotated copy `rotation` (index of 15° steps)."""
        it = self.items[i]
        scene, node, target = self.env.scenes[it.scene], it.node, it.target
        if rotation is not None:
            scene = scene.augmented[rotation]
            node = scene.get_node_by_id(node.id)
            target = _rotate(target, np.deg2rad(AUGMENT_ANGLES_DEG[rotation]))
        state, pred_state = self.hp["state"], self.hp["pred_state"]
        el = list(
            self.tt.get_node_timestep_data(
                self.env,
                scene,
                np.int64(it.t),
                node,
                state,
                pred_state,
                self.edge_types,
                self.hp["maximum_history_length"],
                self.hp["prediction_horizon"],
                self.hp,
            )
        )
        x = el[1].numpy().astype(np.float64)  # (H+1, state) unstandardised history
        y_st = self.env.standardize(target, pred_state[node.type], node.type, mean=x[-1, 0:2])
        el[2] = torch.tensor(target, dtype=torch.float)  # (T, 2) the sample's own target
        el[4] = torch.tensor(y_st, dtype=torch.float)
        return tuple(el)


class TrajectronDataset(torch.utils.data.Dataset):
    """Items of a `SampleIndex`; with `augment`, item i of epoch e is drawn in rotated copy
    rng(seed, e).integers(24)[i] (the official augmentation, reproducible across a resume)."""

    def __init__(self, index: SampleIndex, *, augment: bool = False, seed: int = 0):
        self.index, self.augment, self.seed = index, augment, seed
        self.rotations: np.ndarray | None = None
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        if self.augment:
            rng = np.random.default_rng([self.seed, epoch])
            self.rotations = rng.integers(len(AUGMENT_ANGLES_DEG), size=len(self.index))

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int):
        return self.index.element(i, None if self.rotations is None else int(self.rotations[i]))
