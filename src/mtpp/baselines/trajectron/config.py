"""Trajectron++ hyperparameters for nuScenes vehicles, written out here (no files copied).

Values come from the official repository StanfordASL/Trajectron-plus-plus:
- `experiments/nuScenes/models/int_ee/config.json` (the nuScenes "integration, edge encoding" model
  without map; `int_ee_me` is the same plus map encoding): every model/optimiser value below;
- `experiments/nuScenes/process_data.py`: the VEHICLE standardization, the attention radius (30 m
  VEHICLE-VEHICLE), dt = 0.5 s (2 Hz keyframes) and the state columns.
Deviations, all deliberate and listed: `prediction_horizon` 12 (6 s, the MTPP paper's horizon; the
official nuScenes models use 6 = 3 s), only the VEHICLE node type (PEDESTRIAN entries dropped), and the
train.py argument defaults folded in (edge filters, batch size 256, offline scene graph).

`hyperparams(map=True)` is `int_ee_me` (`experiments/nuScenes/models/int_ee_me/config.json`): the official file
differs from int_ee in `use_map_encoding` only (its `map_encoder` block, below, is the same in both), and so does
ours. The map it encodes is ours, not the nuScenes map API's (`scene_map.py`): 3 channels at the official 3 px/m,
drivable area | lane edges | lane centrelines, in place of (lane | road_segment | drivable_area) | road_divider |
lane_divider. So `map_channels` stays 3 and the CNN is the official one. The lane edges are the outlines of every
lane area (connectors included, a source has no divider layer), and a source without a drivable area (ScenarioNet)
gets its lane corridors. The official patch ([50, 10, 50, 90] px: 16.7 m to each side, 3.3 m behind, 30 m ahead) is
kept, though a 6 s path at 50 km/h runs 83 m.
"""

from __future__ import annotations

import copy
import math
from typing import Final

DT: Final[float] = 0.5  # s, nuScenes keyframes (process_data.py FREQUENCY = 2)

# Node data columns, in order, as process_data.py's `data_columns_vehicle` (heading '°' is in radians).
VEHICLE_COLUMNS: Final[tuple[tuple[str, str], ...]] = (
    ("position", "x"),
    ("position", "y"),
    ("velocity", "x"),
    ("velocity", "y"),
    ("acceleration", "x"),
    ("acceleration", "y"),
    ("heading", "x"),
    ("heading", "y"),
    ("heading", "°"),
    ("heading", "d°"),
    ("velocity", "norm"),
    ("acceleration", "norm"),
)

# process_data.py `standardization['VEHICLE']`.
STANDARDIZATION: Final[dict] = {
    "VEHICLE": {
        "position": {"x": {"mean": 0, "std": 80}, "y": {"mean": 0, "std": 80}},
        "velocity": {"x": {"mean": 0, "std": 15}, "y": {"mean": 0, "std": 15}, "norm": {"mean": 0, "std": 15}},
        "acceleration": {"x": {"mean": 0, "std": 4}, "y": {"mean": 0, "std": 4}, "norm": {"mean": 0, "std": 4}},
        "heading": {
            "x": {"mean": 0, "std": 1},
            "y": {"mean": 0, "std": 1},
            "°": {"mean": 0, "std": math.pi},
            "d°": {"mean": 0, "std": 1},
        },
    }
}

ATTENTION_RADIUS_VEHICLE: Final[float] = 30.0  # m, process_data.py (VEHICLE, VEHICLE)
AUGMENT_ANGLES_DEG: Final[tuple[int, ...]] = tuple(range(0, 360, 15))  # process_data.py train-scene rotations

# experiments/nuScenes/models/int_ee/config.json (VEHICLE parts), prediction_horizon changed to 12.
HYPERPARAMS: Final[dict] = {
    "batch_size": 256,
    "grad_clip": 1.0,
    "learning_rate_style": "exp",
    "learning_rate": 0.003,
    "min_learning_rate": 1e-05,
    "learning_decay_rate": 0.9999,
    "prediction_horizon": 12,  # official: 6 (3 s); MTPP evaluates 6 s
    "minimum_history_length": 1,
    "maximum_history_length": 4,  # 2 s, MTPP's history (data.process.history_steps); official: 8 (4 s)
    "map_encoder": {
        "VEHICLE": {
            "heading_state_index": 6,
            "patch_size": [50, 10, 50, 90],
            "map_channels": 3,
            "hidden_channels": [10, 20, 10, 1],
            "output_size": 32,
            "masks": [5, 5, 5, 3],
            "strides": [2, 2, 1, 1],
            "dropout": 0.5,
        }
    },
    "k": 1,
    "k_eval": 25,
    "kl_min": 0.07,
    "kl_weight": 100.0,
    "kl_weight_start": 0,
    "kl_decay_rate": 0.99995,
    "kl_crossover": 400,
    "kl_sigmoid_divisor": 4,
    "rnn_kwargs": {"dropout_keep_prob": 0.75},
    "MLP_dropout_keep_prob": 0.9,
    "enc_rnn_dim_edge": 32,
    "enc_rnn_dim_edge_influence": 32,
    "enc_rnn_dim_history": 32,
    "enc_rnn_dim_future": 32,
    "dec_rnn_dim": 128,
    "q_z_xy_MLP_dims": None,
    "p_z_x_MLP_dims": 32,
    "GMM_components": 1,
    "log_p_yt_xz_max": 6,
    "N": 1,
    "K": 25,
    "tau_init": 2.0,
    "tau_final": 0.05,
    "tau_decay_rate": 0.997,
    "use_z_logit_clipping": True,
    "z_logit_clip_start": 0.05,
    "z_logit_clip_final": 5.0,
    "z_logit_clip_crossover": 300,
    "z_logit_clip_divisor": 5,
    "dynamic": {
        "VEHICLE": {
            "name": "Unicycle",
            "distribution": True,
            "limits": {"max_a": 4, "min_a": -5, "max_heading_change": 0.7, "min_heading_change": -0.7},
        }
    },
    "state": {
        "VEHICLE": {"position": ["x", "y"], "velocity": ["x", "y"], "acceleration": ["x", "y"], "heading": ["°", "d°"]}
    },
    "pred_state": {"VEHICLE": {"position": ["x", "y"]}},
    "log_histograms": False,
    "dynamic_edges": "yes",
    "edge_state_combine_method": "sum",
    "edge_influence_combine_method": "attention",
    "edge_addition_filter": [0.25, 0.5, 0.75, 1.0],
    "edge_removal_filter": [1.0, 0.0],
    "offline_scene_graph": "yes",
    "incl_robot_node": False,
    "node_freq_mult_train": True,
    "node_freq_mult_eval": False,
    "scene_freq_mult_train": False,
    "scene_freq_mult_eval": False,
    "scene_freq_mult_viz": False,
    "edge_encoding": True,
    "use_map_encoding": False,
    "augment": True,
    "override_attention_radius": [],
}


MAP_KEYS: Final[dict] = {"use_map_encoding": True}  # int_ee_me = int_ee with these values


def hyperparams(*, map: bool = False, **overrides) -> dict:
    """A fresh deep copy of HYPERPARAMS (int_ee; with `map`, int_ee_me) with top-level keys replaced."""
    hp = copy.deepcopy(HYPERPARAMS)
    if map:
        hp.update(copy.deepcopy(MAP_KEYS))
    unknown = [k for k in overrides if k not in hp]
    if unknown:
        raise KeyError(f"unknown Trajectron++ hyperparameter {unknown[0]!r}")
    hp.update(overrides)
    return hp


def standardization() -> dict:
    return copy.deepcopy(STANDARDIZATION)


__all__ = [
    "DT",
    "VEHICLE_COLUMNS",
    "STANDARDIZATION",
    "ATTENTION_RADIUS_VEHICLE",
    "AUGMENT_ANGLES_DEG",
    "HYPERPARAMS",
    "MAP_KEYS",
    "hyperparams",
    "standardization",
]
