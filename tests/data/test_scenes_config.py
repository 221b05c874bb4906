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


def digest(*arrays: np.ndarray) -> str:
    m = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        m.update(str(a.dtype).encode())
        m.update(str(a.shape).encode())
        m.update(a.tobytes())
    return m.hexdigest()[:32]


# -- the v1 world, bit for bit -----------------------------------------------------------------------

@pytest.mark.parametrize("key", sorted(REFERENCE["scenes"]))
def test_v1_corridor_scenes_are_unchanged(key):
    sid, history, density, clutter = key.split(":")
    scene = generate_scene(0, int(sid), float(history), float(density), float(clutter))
    parts = []
    for t in (0.0, -0.5, -float(history)):
        p, b = scene.ego_primitives(t), scene.ego_boxes(t)
        parts += [scene.ego_pose(t), p.kind, p.center, p.half, p.yaw, p.reflectivity, p.instance,
                  b.center, b.size, b.yaw, b.label, b.track_id]
    assert digest(*parts) == REFERENCE["scenes"][key]


@pytest.mark.parametrize("name", sorted(REFERENCE["frames"]))
def test_v1_preset_renders_the_v1_world(name):
    overrides = {"fast-train-p2": {"num_past": 2}, "fast-val-s1-p1": {"num_past": 1, "seed": 1, "split": "val"},
                 "paper-train-p1": {"num_past": 1}}[name]
    base = fast_config(**V1_WORLD) if name.startswith("fast") else DATASETS.preset_config("synthetic", "v1")
    ds = DATASETS.build({**base, **overrides})
    for i, want in REFERENCE["frames"][name].items():
        r = ds.render(int(i))
        f = r.frame
        arrays = [f.key.points, f.key.pose] + [a for p in f.past for a in (p.points, p.pose)]
        arrays += [f.boxes.center, f.boxes.size, f.boxes.yaw, f.boxes.label, f.boxes.ignore, f.boxes.track_id,
                   r.point_counts]
        assert digest(*arrays) == want, (name, i)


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
