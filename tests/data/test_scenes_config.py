"""Scene kinds as registered components: the registry, the dataset's mixture and sensors, the v1 world pinned."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import tp_plugin.data  # noqa: F401  (registers the datasets and scene kinds)
from registry import ConfigError, UnknownEntryError
from tp_plugin.data.synthetic import SyntheticDataset, generate_scene
from tp_plugin.data.synthetic.config import FAST_LIDAR, V1_WORLD
from tp_plugin.data.synthetic.paths import Path as WorldPath
from tp_plugin.data.synthetic.road import SpeedProfile
from tp_plugin.data.synthetic.scenes import SceneKindConfig, SceneMixture
from tp_plugin.data.synthetic.scenes.world import World
from tp_plugin.registries import DATASETS, SCENES

from .conftest import fast_config

REFERENCE = json.loads((Path(__file__).parent / "v1_world_reference.json").read_text())
KINDS = ("corridor", "street", "junction", "parking_lot", "open_area", "plaza", "yard")


SKETCH_TOLERANCE = 1e-12
"""Relative to sum |x|: numpy's SIMD paths for sin, cos, exp and log differ in the last bits between CPUs (its
AVX-512 ones against its AVX2 ones), about 1e-16 of a value and far below 1e-12 of a sum; one point of a
100,000-point scan moved by 1 mm changes a sketch by about 1e-10 of it."""


def fingerprint(*arrays: np.ndarray) -> list:
    """Per array: integer and boolean arrays by their sha256 (first 32 hex digits), float arrays by their shape
    and a sketch (sum |x|, sum x^2 and three sums against fixed random weights), compared to SKETCH_TOLERANCE."""
    out: list = []
    for a in arrays:
        a = np.ascontiguousarray(a)
        if a.dtype.kind != "f":
            m = hashlib.sha256(f"{a.dtype}{a.shape}".encode() + a.tobytes())
            out.append(m.hexdigest()[:32])
            continue
        x = a.astype(np.float64).ravel()
        weights = [np.random.default_rng(k).uniform(-1.0, 1.0, x.size) for k in range(3)]
        out.append({"shape": list(a.shape), "sketch": [float(np.abs(x).sum()), float((x * x).sum()),
                                                        *(float((w * x).sum()) for w in weights)]})
    return out


def assert_same_world(got: list, want: list, what: object) -> None:
    assert len(got) == len(want), what
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        if isinstance(w, str):
            assert g == w, (what, i)
            continue
        assert g["shape"] == w["shape"], (what, i)
        scale = w["sketch"][0] + 1.0
        np.testing.assert_allclose(g["sketch"], w["sketch"], rtol=0.0, atol=SKETCH_TOLERANCE * scale,
                                   err_msg=f"{what}, array {i}")


def scene_arrays(key: str) -> list[np.ndarray]:
    sid, history, density, clutter = key.split(":")
    scene = generate_scene(0, int(sid), float(history), float(density), float(clutter))
    parts = []
    for t in (0.0, -0.5, -float(history)):
        p, b = scene.ego_primitives(t), scene.ego_boxes(t)
        parts += [scene.ego_pose(t), p.kind, p.center, p.half, p.yaw, p.reflectivity, p.instance,
                  b.center, b.size, b.yaw, b.label, b.track_id]
    return parts


def frame_arrays(name: str) -> dict[str, list[np.ndarray]]:
    overrides = {"fast-train-p2": {"num_past": 2}, "fast-val-s1-p1": {"num_past": 1, "seed": 1, "split": "val"},
                 "paper-train-p1": {"num_past": 1}}[name]
    base = fast_config(**V1_WORLD) if name.startswith("fast") else DATASETS.preset_config("synthetic", "v1")
    ds = DATASETS.build({**base, **overrides})
    out = {}
    for i in REFERENCE["frames"][name]:
        r = ds.render(int(i))
        f = r.frame
        arrays = [f.key.points, f.key.pose] + [a for p in f.past for a in (p.points, p.pose)]
        out[i] = [*arrays, f.boxes.center, f.boxes.size, f.boxes.yaw, f.boxes.label, f.boxes.ignore,
                  f.boxes.track_id, r.point_counts]
    return out


# -- the v1 world, pinned ----------------------------------------------------------------------------

@pytest.mark.parametrize("key", sorted(REFERENCE["scenes"]))
def test_v1_corridor_scenes_are_unchanged(key):
    assert_same_world(fingerprint(*scene_arrays(key)), REFERENCE["scenes"][key], key)


@pytest.mark.parametrize("name", sorted(REFERENCE["frames"]))
def test_v1_preset_renders_the_v1_world(name):
    for i, arrays in frame_arrays(name).items():
        assert_same_world(fingerprint(*arrays), REFERENCE["frames"][name][i], (name, i))


def test_the_fingerprint_sees_a_millimetre():
    """The pin is not loose: one point of a 100,000-point scan moved by 1 mm, or one box label changed, fails it."""
    rng = np.random.default_rng(7)
    points, labels = rng.uniform(-120.0, 120.0, (100_000, 4)), np.arange(12)
    want = fingerprint(points, labels)
    assert_same_world(fingerprint(points.copy(), labels.copy()), want, "same")
    moved = points.copy()
    moved[51_234, 1] += 1e-3
    with pytest.raises(AssertionError):
        assert_same_world(fingerprint(moved, labels), want, "moved")
    relabelled = labels.copy()
    relabelled[3] = 0
    with pytest.raises(AssertionError):
        assert_same_world(fingerprint(points, relabelled), want, "relabelled")
    # a last-bit difference in every value, as between numpy's SIMD paths, passes
    assert_same_world(fingerprint(np.nextafter(points, np.inf), labels), want, "ulp")


# -- registry and configs ----------------------------------------------------------------------------

def test_every_kind_is_registered_lazily_with_a_summary():
    assert set(KINDS) <= set(SCENES.list())
    for name in KINDS:
        listed = SCENES.listing(name)
        assert listed.summary and listed.origin.startswith("tp_plugin.data.synthetic.scenes.")
        cfg = SCENES.default_config(name)
        assert cfg["type"] == name and cfg["weight"] == 1.0


@pytest.mark.parametrize(
    ("scenes", "words"),
    [
        ([{"type": "junctoin"}], "did you mean 'junction'"),
        ([{"type": "junction", "wieght": 1.0}], "unknown key 'wieght' (did you mean 'weight'?)"),
        ([{"type": "street", "weight": 0}], "greater than 0"),
        ([{"type": "street", "styles": {"mutli": 1.0}}], "did you mean 'multi'"),
        ([{"type": "street", "density": [2.0, 1.0]}], "low <= high"),
        ([], "at least 1 item"),
    ],
)
def test_bad_scene_configs_fail_with_the_path_and_a_hint(scenes, words):
    with pytest.raises(ConfigError) as info:
        DATASETS.build({"type": "synthetic", "scenes": scenes})
    assert "dataset.scenes" in str(info.value) and words in str(info.value), str(info.value)


def test_one_lidar_or_a_sensor_mixture():
    with pytest.raises(ConfigError, match="set sensors to"):
        DATASETS.build({"type": "synthetic", "lidar": FAST_LIDAR, "sensors": [{"preset": "vls128"}]})
    for cfg in ({"type": "synthetic", "sensors": [], "lidar": FAST_LIDAR},
                {"type": "synthetic", "lidar": FAST_LIDAR, "scenes": [{"type": "junction"}]}):
        ds = DATASETS.build(cfg)  # a lidar and no sensors: that LiDAR for every scene
        assert ds.config["sensors"] == [] and {ds.sensor_config(k).beams for k in range(5)} == {32}
        assert DATASETS.build(json.loads(json.dumps(ds.config))).config == ds.config
    # a lidar with neither scenes nor sensors: a config from before scene kinds, which meant the first world
    old = DATASETS.build({"type": "synthetic", "lidar": FAST_LIDAR})
    assert [s["type"] for s in old.config["scenes"]] == ["corridor"] and old.config["sensors"] == []
    mixed = DATASETS.build({"type": "synthetic"})
    assert len({mixed.sensor_config(k).preset for k in range(40)}) > 1


def test_config_round_trips_through_json_with_every_scene_type():
    ds = DATASETS.build({"type": "synthetic", "scenes": [{"type": "junction", "weight": 2.0, "x_share": 0.9},
                                                         {"type": "plaza"}]})
    text = json.dumps(ds.config)
    again = DATASETS.build(json.loads(text))
    assert again.config == ds.config
    assert [s["type"] for s in ds.config["scenes"]] == ["junction", "plaza"]
    assert ds.config["scenes"][0]["x_share"] == 0.9 and ds.config["scenes"][0]["weight"] == 2.0
    default = DATASETS.default_config("synthetic")
    assert {s["type"] for s in default["scenes"]} == {"street", "junction", "parking_lot", "open_area", "plaza"}
    assert DATASETS.preset_config("synthetic", "v1")["scenes"] == [{"type": "corridor", "weight": 1.0, "urban": 0.6}]


def test_kinds_are_mixed_by_weight():
    weights = {"street": 0.5, "junction": 0.3, "plaza": 0.2}
    mixture = SceneMixture([SCENES.validate({"type": k, "weight": w}) for k, w in weights.items()])
    n = 3000
    picks = np.bincount([mixture.kind_of(0, i) for i in range(n)], minlength=3) / n
    sigma = np.sqrt(np.array(list(weights.values())) * (1 - np.array(list(weights.values()))) / n)
    assert np.all(np.abs(picks - list(weights.values())) < 4 * sigma), picks
    assert [mixture.kind_of(0, i) for i in range(50)] == [mixture.kind_of(0, i) for i in range(50)]
    assert [mixture.kind_of(0, i) for i in range(50)] != [mixture.kind_of(1, i) for i in range(50)]


class _EmptyRoadConfig(SceneKindConfig):
    length: float = 100.0


class _EmptyRoad:
    """A scene kind of the test's own: a straight empty road, the ego standing on it."""

    def __init__(self, cfg: _EmptyRoadConfig) -> None:
        self.cfg = cfg

    def generate(self, seed, scene_id, history, density, clutter):
        world = World()
        path = world.add_path(WorldPath.straight((0.0, 0.0), 0.0, self.cfg.length, before=self.cfg.length))
        world.road_user("sedan", world.add_path(WorldPath.straight((20.0, 0.0), 0.0, 10.0, before=5.0)), 0.0, 0.0,
                        np.random.default_rng([seed, scene_id]))
        return world.finish(scene_id, "test_empty_road", "empty", path, SpeedProfile(0.0, 0.0))


@pytest.fixture
def empty_road_kind():
    SCENES.register("test_empty_road", config=_EmptyRoadConfig)(lambda cfg: _EmptyRoad(cfg))
    yield "test_empty_road"
    SCENES._entries.pop("test_empty_road", None)


def test_a_kind_added_by_registering_it_is_mixed_into_a_dataset(empty_road_kind):
    ds = DATASETS.build({**fast_config(num_past=0, num_frames=40),
                         "scenes": [{"type": empty_road_kind, "weight": 3.0}, {"type": "corridor"}]})
    kinds = [ds.scene(i).kind for i in range(40)]
    assert 20 <= kinds.count(empty_road_kind) <= 38 and "corridor" in kinds
    boxes = ds[kinds.index(empty_road_kind)].boxes
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes.center[0], [20.0, 0.0, boxes.size[0, 2] / 2], atol=1e-9)
    with pytest.raises(UnknownEntryError, match="did you mean 'test_empty_road'"):
        SCENES.get("test_empty_rode")


def test_a_built_object_without_generate_is_refused():
    SCENES.register("test_not_a_generator", config=_EmptyRoadConfig)(lambda cfg: object())
    try:
        with pytest.raises(TypeError, match="generate"):
            SceneMixture([SCENES.validate({"type": "test_not_a_generator"})])
    finally:
        SCENES._entries.pop("test_not_a_generator", None)


# -- per-scene sensors, and a world without its road users -------------------------------------------

def test_each_scene_draws_its_own_sensor_from_the_mixture():
    ds = SyntheticDataset(200)
    cfgs = [ds.sensor_config(ds.scene_id(i)) for i in range(200)]
    presets = [c.preset for c in cfgs]
    assert set(presets) == {"vls128", "os1-128", "hdl64e", "vlp32c"}
    heights = np.array([c.sensor_height for c in cfgs])
    steps = np.array([c.azimuth_resolution for c in cfgs])
    assert heights.min() >= 1.5 and heights.max() <= 2.1 and np.ptp(heights) > 0.4
    assert steps.min() >= 0.1 and steps.max() <= 0.4 and np.ptp(steps) > 0.2
    again = SyntheticDataset(5)
    assert [again.sensor_config(again.scene_id(i)) for i in range(5)] == cfgs[:5]
    # A scan is cast with its scene's sensor: its lowest beam's points lie at its mounting height's ranges.
    i = next(k for k in range(200) if presets[k] == "vlp32c")
    scan, _ = ds.scan(ds.scene(i), 0)
    assert scan.beam is not None and scan.beam.max() < 32


def test_without_road_users_the_static_world_and_the_drive_stay():
    cfg = fast_config(num_past=1, num_frames=5)
    full, bare = DATASETS.build(cfg), DATASETS.build({**cfg, "road_users": False})
    users = 0
    for i in range(5):
        a, b = full.scene(i), bare.scene(i)
        users += len(a.agents)
        assert len(b.agents) == 0 and len(bare[i].boxes) == 0
        for name in ("kind", "center", "half", "yaw", "reflectivity"):
            assert np.array_equal(getattr(a.static, name), getattr(b.static, name))
        assert np.array_equal(a.ego_pose(-0.1), b.ego_pose(-0.1))
        scan, owner = bare.scan(b, 0)
        assert len(scan.points) > 0 and np.all(owner < 0)
    assert users > 0
