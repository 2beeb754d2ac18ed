"""Scene -> samples, cache, split and augmentation on hand-built scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from faults import error
from shapely.geometry import box

from mtpp.data.augment import rotation_angle, upsample_indices
from mtpp.data.cache import SampleCache, build_cache, cache_key, is_complete
from mtpp.data.dataset import SampleDataset, motion_features
from mtpp.data.samples import ProcessConfig, heading_change, lane_label, polyline_distance, process_scene, rotate
from mtpp.data.split import challenge_split, make_split, random_split
from mtpp.domain import LaneGraph, Scene, Track
from mtpp.errors import ConfigError


def straight_scene(name: str = "scene-0001", T: int = 40) -> Scene:
    """Two eastbound lanes (y=0, y=3.5) and one westbound lane (y=-3.5), 400 m long, in 40 m chunks."""
    lanes, succ = {}, {}
    for lane_y, sign, tag in [(0.0, 1, "e0"), (3.5, 1, "e1"), (-3.5, -1, "w0")]:
        ids = []
        for k in range(10):
            x0, x1 = k * 40.0, (k + 1) * 40.0
            xs = np.arange(x0, x1 + 1e-9, 1.0)
            line = np.stack([xs, np.full_like(xs, lane_y)], 1)
            ids.append(f"{tag}-{k}")
            lanes[ids[-1]] = line if sign > 0 else line[::-1].copy()
        order = ids if sign > 0 else ids[::-1]
        for a, b in zip(order[:-1], order[1:]):
            succ[a] = [b]
        succ[order[-1]] = []
    pred = {k: [a for a, v in succ.items() if k in v] for k in lanes}
    ts = np.arange(T) * 0.5
    car = Track(
        xy=np.stack([20 + 10 * ts, np.zeros(T)], 1), valid=np.ones(T, bool), heading=np.zeros(T), category="vehicle.car"
    )
    parked = Track(
        xy=np.tile([100.0, 9.0], (T, 1)), valid=np.ones(T, bool), heading=np.zeros(T), category="vehicle.car"
    )
    ped = Track(
        xy=np.stack([ts, np.full(T, 12.0)], 1),
        valid=np.ones(T, bool),
        heading=np.zeros(T),
        category="human.pedestrian.adult",
    )
    short = Track(
        xy=np.stack([50 + 8 * ts, np.full(T, 3.5)], 1),
        valid=np.arange(T) < 10,
        heading=np.zeros(T),
        category="vehicle.truck",
    )
    return Scene(
        name=name,
        map_name="boston-seaport",
        dt=0.5,
        timestamps=ts,
        tracks={"car": car, "parked": parked, "ped": ped, "short": short},
        lanes=LaneGraph(lanes, succ, pred),
        drivable=box(-5, -6, 405, 6),
    )


CFG = ProcessConfig(smoothing=False, raster_size=16, raster_extent=32.0, raster_resolution=0.5)


def test_process_scene_counts_and_values():
    arrays, instances, counts = process_scene(straight_scene(), CFG)
    # car: 40 keyframes, windows of 4 past + current + 12 future -> 40 - 16 = 24 samples, all kept.
    assert counts["candidates"] == 24 + 24  # car and parked car (short truck has only 10 valid steps)
    assert counts["dropped_off_lane"] == 24  # the parked car, 9 m from every lane
    assert counts["tracks_not_vehicle"] == 1  # the pedestrian
    assert counts["kept"] == len(arrays["history"]) == 24
    assert instances[0] == "car"
    h, f = arrays["history"][0], arrays["future"][0]
    np.testing.assert_allclose(h[-1], 0.0)
    np.testing.assert_allclose(h[0], [-20.0, 0.0], atol=1e-6)  # 4 steps of 5 m behind
    np.testing.assert_allclose(f[-1], [60.0, 0.0], atol=1e-6)  # 12 steps of 5 m ahead
    # middle lane = y 0, left = the eastbound y 3.5 lane; the westbound lane is direction-filtered.
    np.testing.assert_array_equal(arrays["lane_mask"][0], [True, True, False])
    np.testing.assert_allclose(arrays["lanes"][0, 0, :, 1], 3.5, atol=1e-6)
    np.testing.assert_allclose(arrays["lanes"][0, 1, :, 1], 0.0, atol=1e-6)
    assert np.all(arrays["lane_label"] == 1)  # it drives on the middle lane
    assert not arrays["turn"].any()
    # raster: the road strip |y| < 6 is drivable, the patch covers +-16 m.
    R = CFG.raster_size
    patch = np.unpackbits(arrays["raster"][0])[: R * R].reshape(R, R)
    assert 0.2 < patch.mean() < 0.6


def test_heading_frame_rotates_to_plus_x():
    scene = straight_scene()
    tr = scene.tracks["car"]
    tr.xy = tr.xy[:, ::-1].copy()  # now drives north along x = 0 ... off the lanes; rotate lanes too
    scene.lanes.centerlines = {k: v[:, ::-1].copy() for k, v in scene.lanes.centerlines.items()}
    scene.drivable = None
    arrays, _, _ = process_scene(scene, ProcessConfig(smoothing=False, frame="heading", raster_size=0))
    assert len(arrays["history"]) == 24
    np.testing.assert_allclose(arrays["rotation"], np.pi / 2)
    np.testing.assert_allclose(arrays["future"][0, -1], [60.0, 0.0], atol=1e-6)


def test_helpers_known_answers():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(polyline_distance(np.array([[5.0, 2.0], [-3.0, 4.0]]), line), [2.0, 5.0])
    lanes = np.stack([np.stack([np.arange(18.0), np.full(18, y)], 1) for y in (3.0, 0.0, -3.0)])
    fut = np.stack([np.arange(12.0), np.full(12, -2.5)], 1)
    assert lane_label(fut, lanes, np.array([True, True, True])) == 2
    assert lane_label(fut, lanes, np.array([True, True, False])) == 1
    h = np.array([[0.0, 0.0], [1.0, 0.0]])
    f = np.array([[2.0, 0.0], [2.0, 1.0]])
    assert heading_change(h, f) == pytest.approx(np.pi / 2)
    assert heading_change(h, f, (0.1, -0.2)) == pytest.approx(0.3)  # annotated headings win
    assert heading_change(h, f, (3.0, -3.0)) == pytest.approx(2 * np.pi - 6.0)  # wrapped
    assert heading_change(h, f, (np.nan, 0.0)) == pytest.approx(np.pi / 2)
    jitter = np.array([[0.0, 0.0], [0.05, 0.0]])  # a stopped car without a heading: its direction is noise
    assert heading_change(jitter, np.array([[0.0, 0.0], [0.0, -0.04]]), (np.nan, np.nan), min_step=0.5) == 0.0
    assert heading_change(h, f, (np.nan, np.nan), min_step=0.5) == pytest.approx(np.pi / 2)  # moving: kept
    np.testing.assert_allclose(rotate(np.array([[1.0, 0.0]]), np.pi / 2), [[0.0, 1.0]], atol=1e-12)
    feats = motion_features(np.stack([np.arange(5.0) * 2, np.zeros(5)], 1), dt=0.5)
    np.testing.assert_allclose(feats[:, 2], 4.0)  # vx = 2 m / 0.5 s
    np.testing.assert_allclose(feats[:, 4], 0.0)


def test_cache_roundtrip_and_determinism(tmp_path):
    scenes = [straight_scene(f"scene-{i:04d}") for i in (1, 2, 3)]
    src = {"kind": "hand-built"}
    a = build_cache(iter(scenes), CFG, tmp_path / cache_key(src, CFG), source=src, num_workers=1)
    b = build_cache(iter(scenes), CFG, tmp_path / "other", source=src, num_workers=2)
    ca, cb = SampleCache(a), SampleCache(b)
    assert len(ca) == 72 and ca.report["kept"] == 72 and ca.report["scenes"] == 3
    for k in ca.arrays:
        np.testing.assert_array_equal(ca.arrays[k], cb.arrays[k])
    assert ca.sample_id(0) == ("scene-0001", "car", 4)
    assert cache_key(src, CFG) == cache_key(dict(src), ProcessConfig(**CFG.to_dict()))
    assert cache_key(src, CFG) != cache_key(src, ProcessConfig(**{**CFG.to_dict(), "max_angle_deg": 20.0}))


def test_cache_arrays_are_streamed_byte_identical(tmp_path):
    """The writer appends each scene's rows as they come; every .npy is byte for byte what np.save of the
    concatenated scene arrays (the writer before streaming) gave, also with a scene without samples between."""
    import io

    from mtpp.data.samples import ARRAY_FIELDS

    scenes = [straight_scene("scene-0001"), straight_scene("scene-0002", T=10), straight_scene("scene-0003")]
    folder = build_cache(iter(scenes), CFG, tmp_path / "c", source={}, num_workers=1)
    per_scene = [process_scene(s, CFG) for s in scenes]
    assert [len(a["history"]) for a, _i, _c in per_scene] == [24, 0, 24]  # T=10: no 2 s + 6 s window
    offset = 0
    for i, (arrays, insts, _c) in enumerate(per_scene):  # what the writer adds: scene and global instance indices
        arrays["scene"] = np.full(len(arrays["history"]), i, np.int32)
        arrays["instance"] = arrays["instance"] + offset
        offset += len(insts)
    for k in ARRAY_FIELDS:
        expected = io.BytesIO()
        np.save(expected, np.concatenate([a[k] for a, _i, _c in per_scene]))
        assert (folder / f"{k}.npy").read_bytes() == expected.getvalue(), k
    cache = SampleCache(folder)
    assert len(cache) == 48 and cache.arrays["history"].shape == (48, 5, 2)
    np.testing.assert_array_equal(cache.arrays["scene"], np.repeat([0, 2], 24))
    assert sorted(p.name for p in folder.iterdir() if p.suffix == ".rows") == []  # the row files are gone


def test_incomplete_cache_is_rebuilt(tmp_path):
    folder = tmp_path / "k"
    folder.mkdir()
    (folder / "history.npy").write_bytes(b"half-written")
    assert not is_complete(folder)
    build_cache(iter([straight_scene()]), CFG, folder, source={}, num_workers=1)
    assert is_complete(folder) and len(SampleCache(folder)) == 24


def test_random_split_is_seeded_and_disjoint():
    names = [f"scene-{i:04d}" for i in range(50)]
    s = random_split(names, (0.8, 0.1, 0.1), seed=3)
    assert [len(s[k]) for k in ("train", "val", "test")] == [40, 5, 5]
    assert set(s["train"]).isdisjoint(s["val"]) and set(s["val"]).isdisjoint(s["test"])
    assert s == random_split(names, (0.8, 0.1, 0.1), seed=3) != random_split(names, (0.8, 0.1, 0.1), seed=4)


def test_challenge_split_uses_official_lists():
    from nuscenes.utils.splits import create_splits_scenes

    off = create_splits_scenes()
    names = off["train"][195:205] + off["val"][:3]
    s = challenge_split(names)
    assert s["train"] == sorted(off["train"][200:205])
    assert s["val"] == sorted(off["train"][195:200])
    assert s["test"] == sorted(off["val"][:3])


def test_split_settings_the_kind_ignores_are_refused():
    """Fault injection: ratios with kind=challenge, scene names with kind=random or challenge, are not ignored."""
    from nuscenes.utils.splits import create_splits_scenes

    off = create_splits_scenes()
    names = off["train"][195:205] + off["val"][:3]
    for kind, kw, names_in_msg in (
        ("challenge", {"ratios": [0.5, 0.25, 0.25]}, ("data.split.ratios=[0.5, 0.25, 0.25]", "kind=challenge")),
        ("random", {"test": names[:1]}, ("data.split.test", "kind=random", "kind=scenes")),
        ("challenge", {"val": "train"}, ("data.split.val", "kind=challenge")),
    ):
        with pytest.raises(ConfigError) as e:
            make_split(kind, names, **kw)
        error(f"{kind} with {kw}", e, *names_in_msg)
    assert make_split("challenge", names, [0.8, 0.1, 0.1]) == challenge_split(names)  # the default is no setting
    assert make_split("scenes", names, (0.8, 0.2, 0.0), test=names[:1])["test"] == names[:1]  # crossval's folds


def test_upsampling_repeats_only_turns():
    rows = np.arange(10)
    turn = np.zeros(10, bool)
    turn[[2, 7]] = True
    up = upsample_indices(rows, turn, 6)
    assert len(up) == 10 + 2 * 5
    assert np.bincount(up)[2] == 6 and np.bincount(up)[0] == 1
    assert rotation_angle(0) == 0.0 and rotation_angle(25) == pytest.approx(np.deg2rad(15.0))


def test_rotation_keeps_constant_prediction_ade(tmp_path):
    from mtpp.metrics import displacement_metrics

    folder = build_cache(iter([straight_scene()]), CFG, tmp_path / "c", source={}, num_workers=1)
    cache = SampleCache(folder)
    rows = np.arange(len(cache))
    results = []
    for aug in (False, True):
        torch.manual_seed(0)
        ds = SampleDataset(cache, rows, rotate_aug=aug)
        items = [ds[i] for i in range(len(ds))]
        m = displacement_metrics("test/")
        for b in items:
            # a constant prediction: the current position (frame origin) at every step
            m.update(torch.zeros(1, 1, 12, 2), torch.ones(1, 1), b.future[None])
        results.append({k: float(v) for k, v in m.compute().items()})
        if aug:
            angles = {round(float(b.rotation), 6) for b in items}
            assert len(angles) > 3  # really rotated
            # frame -> world still maps the future onto the same world points
            b = items[5]
            c, s = np.cos(float(b.rotation)), np.sin(float(b.rotation))
            world = b.future.double().numpy() @ np.array([[c, s], [-s, c]]) + b.origin.numpy()
            np.testing.assert_allclose(
                world, np.asarray(cache.arrays["future"][5]) + cache.arrays["origin"][5], atol=1e-4
            )
    for k in results[0]:
        assert results[0][k] == pytest.approx(results[1][k], rel=1e-5)


def test_agent_direction_uses_heading_when_stopped():
    from mtpp.data.samples import agent_direction

    xy = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0], [3.01, 4.0]])
    heading = np.array([0.0, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(agent_direction(xy, heading, 2, min_step=0.5), [3.0, 4.0])  # moving: X_t
    np.testing.assert_allclose(agent_direction(xy, heading, 3, min_step=0.5), [0.0, 1.0], atol=1e-12)  # stopped
    np.testing.assert_allclose(agent_direction(xy, np.full(4, np.nan), 3, min_step=0.5), [0.0, 0.0])  # unknown


def test_scale_augmentation_known_answers(tmp_path):
    from mtpp.data.augment import scale_factor, scale_patch

    draws = range(2000)
    s = np.array([scale_factor(d, 0.8, 1.5) for d in draws])
    assert s.min() >= 0.8 and s.max() <= 1.5 and len(np.unique(s)) == len(s)
    # log-uniform: the log-midpoint splits the draws in halves
    assert abs(np.mean(s < np.sqrt(0.8 * 1.5)) - 0.5) < 0.05
    assert scale_factor(7, 2.0, 2.0) == pytest.approx(2.0) and scale_factor(7, 0.8, 1.5) == scale_factor(7, 0.8, 1.5)
    # a 5-cell patch magnified 2x about its centre (2): output cell i reads input round(2 + (i - 2) / 2)
    patch = np.arange(25).reshape(5, 5)
    np.testing.assert_array_equal(scale_patch(patch, 2.0)[0], [6, 7, 7, 7, 8])
    np.testing.assert_array_equal(scale_patch(patch, 1.0), patch)

    folder = build_cache(iter([straight_scene()]), CFG, tmp_path / "c", source={}, num_workers=1)
    cache = SampleCache(folder)
    rows = np.arange(len(cache))
    plain = SampleDataset(cache, rows)[(3, 25)]
    double = SampleDataset(cache, rows, scale_aug=(2.0, 2.0))[(3, 25)]  # scale only: the draw's angle is unused
    torch.testing.assert_close(double.history, 2 * plain.history)
    torch.testing.assert_close(double.future, 2 * plain.future)
    torch.testing.assert_close(double.lanes, 2 * plain.lanes)
    torch.testing.assert_close(double.features, 2 * plain.features)  # positions, velocities, accelerations x 2
    assert double.lane_label == plain.lane_label and torch.equal(double.lane_mask, plain.lane_mask)
    both = SampleDataset(cache, rows, rotate_aug=True, scale_aug=(2.0, 2.0))[(3, 25)]  # then rotated 15 degrees
    assert float(both.rotation) == pytest.approx(float(plain.rotation) - np.deg2rad(15.0))
    torch.testing.assert_close(both.future.norm(dim=-1), 2 * plain.future.norm(dim=-1))


def test_mirror_augmentation_known_answers(tmp_path):
    from mtpp.data.augment import mirror_sample, mirrored, scale_factor

    # one hand-built sample: a car at 5 m/s with a left lane 3.5 m away (its label) and no right lane
    hist = np.array([[-10.0, 1.0], [-5.0, 0.5], [0.0, 0.0]])
    lanes = np.zeros((3, 2, 2))
    lanes[0], lanes[1] = [[0.0, 3.5], [5.0, 3.5]], [[0.0, 0.0], [5.0, 0.0]]
    raster = np.arange(9).reshape(3, 3)
    h, f, ln, m, lab, r = mirror_sample(hist, hist[::-1], lanes, np.array([True, True, False]), 0, raster)
    np.testing.assert_array_equal(h, [[-10.0, -1.0], [-5.0, -0.5], [0.0, 0.0]])
    np.testing.assert_array_equal(ln[2], [[0.0, -3.5], [5.0, -3.5]])  # the left lane is now on the right
    np.testing.assert_array_equal(ln[0], 0.0)  # and the missing right lane on the left
    assert m.tolist() == [False, True, True] and lab == 2
    np.testing.assert_array_equal(r, [[6, 7, 8], [3, 4, 5], [0, 1, 2]])  # rows run along -y
    twice = mirror_sample(h, f, ln, m, lab, r)
    np.testing.assert_array_equal(twice[0], hist)
    np.testing.assert_array_equal(twice[5], raster)
    assert twice[4] == 0 and twice[3].tolist() == [True, True, False]
    # the draw decides with probability p, independently of the scale it also decides
    draws = range(4000)
    flips = np.array([mirrored(d, 0.5) for d in draws])
    assert abs(flips.mean() - 0.5) < 0.03 and not mirrored(3, 0.0) and all(mirrored(d, 1.0) for d in range(50))
    big = np.array([scale_factor(d, 0.8, 1.5) for d in draws]) > np.sqrt(0.8 * 1.5)
    assert abs(np.mean(flips[big]) - np.mean(flips[~big])) < 0.05
    # through the dataset: every coordinate's y (position, velocity, acceleration) changes sign
    folder = build_cache(iter([straight_scene()]), CFG, tmp_path / "c", source={}, num_workers=1)
    cache = SampleCache(folder)
    rows = np.arange(len(cache))
    plain = SampleDataset(cache, rows)[(3, 25)]
    mirror = SampleDataset(cache, rows, mirror_aug=1.0)[(3, 25)]
    flip = torch.tensor([1.0, -1.0])
    torch.testing.assert_close(mirror.future, plain.future * flip)
    torch.testing.assert_close(mirror.features, plain.features * flip.repeat(3))
    torch.testing.assert_close(mirror.lanes, (plain.lanes * flip)[[2, 1, 0]])
    assert int(mirror.lane_label) == [2, 1, 0][int(plain.lane_label)]


def test_scale_augmentation_config_is_checked(compose_config, tmp_path):
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    from mtpp.errors import ConfigError

    cfg = compose_config("train", "data.scale=[1.5,0.8]", f"paths.data_dir={tmp_path}")
    with pytest.raises(InstantiationException) as err:  # Hydra wraps it; mtpp.cli prints the cause in one line
        instantiate(cfg.data)
    assert isinstance(err.value.__cause__, ConfigError)
    assert "data.scale=[1.5, 0.8]: must be null or [low, high]" in str(err.value.__cause__)
    dm = instantiate(compose_config("train", "data.scale=[0.8,1.5]", f"paths.data_dir={tmp_path}").data)
    assert dm.scale == (0.8, 1.5)
    with pytest.raises(InstantiationException) as err:
        instantiate(compose_config("train", "data.mirror=1.5", f"paths.data_dir={tmp_path}").data)
    assert "data.mirror=1.5: must be a number in [0, 1]" in str(err.value.__cause__)
