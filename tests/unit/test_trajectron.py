"""Trajectron++ baseline: conversion of our scenes to its node state, the predictions file format and the
import path (no `trajectron` needed); with the package (installed by `make install`, so CI runs these): MTPP's
own samples as its items, a few training iterations on a tiny world through the CLI, its predictions file, their
scoring by mtpp.compare, resume, causality and leave-one-scene-out (tests/integration/test_trajectron_run.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.config import DT, VEHICLE_COLUMNS
from mtpp.baselines.trajectron.convert import sample_keys, scene_arrays, vehicle_state
from mtpp.baselines.trajectron.external import load_external_predictions, write_predictions
from mtpp.data.smoothing import filter_track
from mtpp.domain import LaneGraph, Scene, Track
from mtpp.errors import DataError

COL = {c: i for i, c in enumerate(VEHICLE_COLUMNS)}


def _needs_trajectron():
    if not compat.available():
        pytest.skip(
            "the optional `trajectron` package (Trajectron++ 0.1.3) is not installed or not importable: "
            "make install (pip install --no-deps trajectron==0.1.3 && pip install -e '.[trajectron]')"
        )
    return compat.load()


def _track(xy, category="vehicle.car", valid=None, heading=None):
    xy = np.asarray(xy, float)
    valid = np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool)
    if heading is None:
        d = np.gradient(xy, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
    return Track(xy=xy, valid=valid, heading=np.asarray(heading, float), category=category)


def _scene(tracks: dict, T: int, name="scene-0001") -> Scene:
    return Scene(
        name=name,
        map_name="boston-seaport",
        dt=DT,
        timestamps=np.arange(T) * DT,
        tracks=tracks,
        lanes=LaneGraph(centerlines={}),
    )


def _straight(T, p0=(1000.0, 2000.0), v=(8.0, 3.0), a=(0.0, 0.0)):
    t = np.arange(T)[:, None] * DT
    return np.asarray(p0) + np.asarray(v) * t + 0.5 * np.asarray(a) * t**2


def _demo_scene(T=30):
    rng = np.random.default_rng(0)
    curve_t = np.arange(T) * DT
    curve = np.stack([1050 + 20 * np.cos(0.2 * curve_t), 2010 + 20 * np.sin(0.2 * curve_t)], 1)
    gap_valid = np.ones(T, bool)
    gap_valid[10:13] = False
    tracks = {
        "car": _track(_straight(T, a=(0.4, -0.2)) + rng.normal(0, 0.05, (T, 2))),
        "curve": _track(curve, "vehicle.bus.rigid"),
        "gap": _track(_straight(T, p0=(990.0, 1990.0)), "vehicle.truck", valid=gap_valid),
        "ped": _track(_straight(T, v=(1.0, 0.0)), "human.pedestrian.adult"),
        "ego": _track(_straight(T, p0=(980.0, 2000.0)), "vehicle.ego"),
    }
    return _scene(tracks, T)


# ----------------------------------------------------------------------------- conversion (fast)


def test_scene_arrays_nodes_and_columns_match_our_tracks():
    scene = _demo_scene()
    sa = scene_arrays(scene, smoothing="none")
    ids = [n.node_id for n in sa.nodes]
    assert ids == ["car", "curve", "gap#0", "gap#13"]  # no pedestrian, no ego, one node per valid run
    assert [n.first_timestep for n in sa.nodes] == [0, 0, 0, 13]
    assert {n.instance for n in sa.nodes} == {"car", "curve", "gap"}
    # offset: round(min - 50) per axis over the vehicles at the first keyframe (causal, unlike process_data.py's)
    first = np.stack([scene.tracks[k].xy[0] for k in ("car", "curve", "gap")])
    np.testing.assert_array_equal(sa.offset, np.round(first.min(0) - 50))
    for node in sa.nodes:
        tr = scene.tracks[node.instance]
        sl = slice(node.first_timestep, node.first_timestep + len(node.data))
        xy = tr.xy[sl]
        d = node.data
        assert d.shape == (len(xy), len(VEHICLE_COLUMNS))
        np.testing.assert_allclose(d[:, [COL["position", "x"], COL["position", "y"]]], xy - sa.offset, atol=1e-9)
        v = np.diff(xy, axis=0) / DT
        np.testing.assert_allclose(d[1:, [COL["velocity", "x"], COL["velocity", "y"]]], v, atol=1e-9)
        np.testing.assert_allclose(d[0, [COL["velocity", "x"], COL["velocity", "y"]]], v[0], atol=1e-9)
        acc = np.diff(d[:, [COL["velocity", "x"], COL["velocity", "y"]]], axis=0) / DT
        np.testing.assert_allclose(d[1:, [COL["acceleration", "x"], COL["acceleration", "y"]]], acc, atol=1e-9)
        yaw = d[:, COL["heading", "°"]]
        np.testing.assert_allclose(np.cos(yaw), np.cos(tr.heading[sl]), atol=1e-9)
        np.testing.assert_allclose(np.sin(yaw), np.sin(tr.heading[sl]), atol=1e-9)
        assert np.all(np.abs(yaw) <= np.pi)
        dyaw = d[:, COL["heading", "d°"]]
        np.testing.assert_allclose(dyaw[1:], np.diff(np.unwrap(tr.heading[sl])) / DT, atol=1e-9)
        speed = np.linalg.norm(d[:, [COL["velocity", "x"], COL["velocity", "y"]]], axis=1)
        np.testing.assert_allclose(d[:, COL["velocity", "norm"]], speed, atol=1e-12)
        unit = d[:, [COL["heading", "x"], COL["heading", "y"]]]
        np.testing.assert_allclose(np.linalg.norm(unit[speed > 1], axis=1), 1.0, atol=1e-9)
    curve = sa.nodes[1].data
    np.testing.assert_allclose(curve[2:-2, COL["heading", "d°"]], 0.2, atol=0.01)  # rad/s of the circle


def test_scene_arrays_use_our_causal_input_positions():
    scene = _demo_scene()
    sa = scene_arrays(scene)  # default: the causal forward filter, as MTPP's samples
    tr = scene.tracks["car"]
    expected = filter_track(tr.xy, tr.valid, DT) - sa.offset
    np.testing.assert_allclose(sa.nodes[0].data[:, :2], expected, atol=1e-9)


def test_stationary_track_is_held_and_nan_heading_filled():
    xy = np.array([[5.0, 5.0], [5.1, 5.0], [5.05, 5.1], [5.0, 5.05]])
    d = vehicle_state(xy, np.array([0.3, np.nan, 0.3, 0.3]))
    np.testing.assert_allclose(d[:, :2], np.repeat(xy[:1], 4, 0))
    np.testing.assert_allclose(d[:, 2:6], 0.0)
    np.testing.assert_allclose(d[:, COL["heading", "°"]], 0.3)
    moving = vehicle_state(_straight(5, p0=(0, 0), v=(0, 5)), np.full(5, np.nan))
    np.testing.assert_allclose(moving[:, COL["heading", "°"]], np.pi / 2)


def test_node_rows_depend_on_the_past_only():
    """Row t of a node's state never changes when positions or yaws after t change (the honest protocol): the
    heading fill looks back, and scene_arrays does not hold a track still because its whole path is short."""
    T, K = 20, 9
    rng = np.random.default_rng(3)
    xy = _straight(T, v=(0.05, 0.0)) + rng.normal(0, 0.01, (T, 2))  # nearly still: < 1 m over the track
    yaw = np.full(T, 0.4)
    yaw[[2, 3, 12]] = np.nan
    scene = _scene({"car": _track(xy, heading=yaw)}, T)
    edited = _scene(
        {
            "car": _track(
                np.r_[xy[: K + 1], xy[K + 1 :] + 30.0], heading=np.r_[yaw[: K + 1], np.full(T - K - 1, np.nan)]
            )
        },
        T,
    )
    a, b = scene_arrays(scene, smoothing="filter"), scene_arrays(edited, smoothing="filter")
    ra = a.nodes[0].data[: K + 1].copy()
    rb = b.nodes[0].data[: K + 1].copy()
    np.testing.assert_array_equal(a.offset, b.offset)  # decided at the first keyframe
    np.testing.assert_allclose(ra, rb, atol=1e-9)


def test_sample_keys_are_full_windows_of_vehicles():
    scene = _demo_scene(T=30)
    keys = sample_keys(scene, 4, 12)
    by = {}
    for inst, t in keys:
        by.setdefault(inst, []).append(t)
    assert set(by) == {"car", "curve", "gap"}  # not the pedestrian nor the ego
    assert by["car"] == list(range(4, 30 - 12))
    assert by["gap"] == [17]  # valid 0-9 and 13-29: only the second run holds a 17-keyframe window


# ----------------------------------------------------------------------------- predictions files (fast)


def _arrays(n=3, k=1):
    rng = np.random.default_rng(1)
    return dict(
        scene=np.array([f"scene-{i:04d}" for i in range(n)]),
        instance=np.array(["a", "b", "c"][:n]),
        keyframe=np.arange(n) + 4,
        paths=rng.normal(size=(n, k, 12, 2)) * 10 + 1000,
    )


def test_write_and_load_npz_roundtrip(tmp_path):
    a = _arrays()
    p = write_predictions(tmp_path / "pred.npz", **a)
    assert p == tmp_path / "pred.npz" and p.is_file()
    got = load_external_predictions(p, expected_steps=12)
    assert got["paths"].shape == (3, 1, 12, 2) and got["paths"].dtype == np.float64
    np.testing.assert_array_equal(got["probs"], np.ones((3, 1)))
    np.testing.assert_array_equal(got["scene"], a["scene"])
    np.testing.assert_array_equal(got["keyframe"], a["keyframe"])
    np.testing.assert_allclose(got["paths"], a["paths"])
    np.savez(
        tmp_path / "three_d.npz",
        scene=a["scene"],
        instance=a["instance"],
        keyframe=a["keyframe"],
        paths=a["paths"][:, 0],
    )
    assert load_external_predictions(tmp_path / "three_d.npz")["paths"].shape == (3, 1, 12, 2)


def _records(a: dict) -> list[dict]:
    """The JSON list form of predictions `a`: one record per sample, its first path."""
    return [
        {
            "scene": str(a["scene"][i]),
            "instance": str(a["instance"][i]),
            "keyframe": int(a["keyframe"][i]),
            "path": a["paths"][i, 0].tolist(),
        }
        for i in range(len(a["scene"]))
    ]


def test_load_json_both_forms(tmp_path):
    a = _arrays(2)
    recs = _records(a)
    (tmp_path / "list.json").write_text(json.dumps(recs))
    got = load_external_predictions(tmp_path / "list.json")
    np.testing.assert_allclose(got["paths"], a["paths"])
    multi = [
        {**{k: r[k] for k in ("scene", "instance", "keyframe")}, "paths": [r["path"], r["path"]], "probs": [0.7, 0.3]}
        for r in recs
    ]
    (tmp_path / "obj.json").write_text(json.dumps({"predictions": multi}))
    got = load_external_predictions(tmp_path / "obj.json")
    assert got["paths"].shape == (2, 2, 12, 2)
    np.testing.assert_allclose(got["probs"], [[0.7, 0.3]] * 2)


def _bad_npz(tmp_path, name, **changes):
    a = _arrays()
    a.update(changes)
    a = {k: v for k, v in a.items() if v is not None}
    np.savez(tmp_path / name, **a)
    return tmp_path / name


@pytest.mark.parametrize(
    "name,changes,needle",
    [
        ("nokey.npz", dict(keyframe=None), "'keyframe'"),
        ("shape.npz", dict(paths=np.zeros((3, 12, 3))), "'paths'"),
        ("len.npz", dict(instance=np.array(["a", "b"])), "'instance'"),
        ("nan.npz", dict(paths=np.full((3, 1, 12, 2), np.nan)), "non-finite"),
        (
            "dup.npz",
            dict(scene=np.array(["s", "s", "t"]), instance=np.array(["a", "a", "b"]), keyframe=np.array([4, 4, 4])),
            "duplicate",
        ),
        ("neg.npz", dict(keyframe=np.array([-1, 2, 3])), "'keyframe'"),
        ("probs.npz", dict(probs=np.ones((3, 2))), "'probs'"),
    ],
)
def test_load_npz_errors_name_file_and_key(tmp_path, name, changes, needle):
    p = _bad_npz(tmp_path, name, **changes)
    with pytest.raises(DataError) as e:
        load_external_predictions(p)
    msg = str(e.value)
    assert name in msg and needle in msg and "\n" not in msg


def test_load_steps_and_json_errors(tmp_path):
    p = write_predictions(tmp_path / "p.npz", **_arrays())
    with pytest.raises(DataError, match="expected 6"):
        load_external_predictions(p, expected_steps=6)
    cases = {
        "broken.json": "{not json",
        "noobj.json": json.dumps({"preds": []}),
        "nokf.json": json.dumps([{"scene": "s", "instance": "a", "path": [[0, 0]] * 12}]),
        "kftype.json": json.dumps([{"scene": "s", "instance": "a", "keyframe": "4", "path": [[0, 0]] * 12}]),
        "badpath.json": json.dumps([{"scene": "s", "instance": "a", "keyframe": 4, "path": [[0, 0, 0]] * 12}]),
        "mixed.json": json.dumps(
            [
                {"scene": "s", "instance": "a", "keyframe": 4, "path": [[0, 0]] * 12},
                {"scene": "s", "instance": "b", "keyframe": 4, "path": [[0, 0]] * 6},
            ]
        ),
        "empty.json": "[]",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(DataError) as e:
            load_external_predictions(tmp_path / name)
        assert name in str(e.value) and "\n" not in str(e.value), name
    with pytest.raises(DataError, match="does not exist"):
        load_external_predictions(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(DataError, match="junk.npz"):
        load_external_predictions(tmp_path / "junk.npz")


def test_cli_import_path(tmp_path):
    from mtpp.baselines.trajectron.run import main

    a = _arrays(2)
    recs = _records(a)
    (tmp_path / "ext.json").write_text(json.dumps(recs))
    assert main(["import", str(tmp_path / "ext.json"), "--out", str(tmp_path / "out.npz")]) == 0
    assert load_external_predictions(tmp_path / "out.npz")["paths"].shape == (2, 1, 12, 2)
    (tmp_path / "bad.json").write_text("[1]")
    assert main(["import", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x.npz")]) == 2


# ----------------------------------------------------------------------------- with the package


def test_trajectron_nodes_from_our_arrays():
    tt = _needs_trajectron()
    from mtpp.baselines.trajectron.config import hyperparams
    from mtpp.baselines.trajectron.convert import to_environment

    sa = scene_arrays(_demo_scene(), smoothing="none")
    env = to_environment(tt, [sa], hyperparams(), augment=True)
    scene = env.scenes[0]
    assert len(scene.nodes) == len(sa.nodes) and len(scene.augmented) == 24
    node = scene.nodes[0]
    state = hyperparams()["state"]["VEHICLE"]
    x = node.get(np.array([3, 5]), state)  # (3, 8) position, velocity, acceleration, heading °/d°
    np.testing.assert_allclose(x[:, :2], sa.nodes[0].data[3:6, :2])
    np.testing.assert_allclose(x[:, 6], sa.nodes[0].data[3:6, COL["heading", "°"]])
    xs = sa.nodes[0].data[:, 0]
    np.testing.assert_allclose(tt.derivative_of(xs, DT), sa.nodes[0].data[:, COL["velocity", "x"]], atol=1e-9)
    # a rotated copy keeps speeds and distances
    aug = scene.augmented[6]  # 90°
    np.testing.assert_allclose(
        aug.nodes[0].data.data[:, COL["velocity", "norm"]], sa.nodes[0].data[:, COL["velocity", "norm"]], atol=1e-9
    )
