"""Properties of the generated scene kinds, each checked against an oracle of its own (shapely polygons,
finite differences of the motion, the rendered points), over scenes of every kind."""

from __future__ import annotations

import numpy as np
import pytest
from shapely import Polygon, STRtree, contains_xy, unary_union
from shapely.geometry import Point

import tp_plugin.data  # noqa: F401  (registers the datasets and scene kinds)
from tp_plugin.data import CLASS_NAMES
from tp_plugin.data.synthetic import SyntheticDataset
from tp_plugin.data.synthetic.config import FAST_LIDAR, V1_WORLD
from tp_plugin.data.synthetic.primitives import BOX, CYLINDER

GENERATED = ("street", "junction", "parking_lot", "open_area", "plaza", "yard")
PER_KIND = 5
VEHICLE, VULNERABLE, PEDESTRIAN = (CLASS_NAMES.index(n) for n in ("Vehicle", "VulnerableVehicle", "Pedestrian"))


def dataset(kind: str, n: int = PER_KIND, **fields) -> SyntheticDataset:
    return SyntheticDataset(n, split="val", num_past=3, scenes=[{"type": kind}], sensors=[], lidar=FAST_LIDAR, **fields)


@pytest.fixture(scope="module")
def scenes() -> dict[str, list]:
    return {kind: [dataset(kind).scene(i) for i in range(PER_KIND)] for kind in GENERATED}


def rect(x, y, yaw, hx, hy) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    return Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in corners])


def prop_footprints(scene) -> dict[int, Polygon]:
    """Per prop: the union of the ground-level parts of its solids (those starting within 1.2 m of its lowest
    one; boxes as rectangles, round solids as their footprint circles), from the static primitives alone."""
    p, group = scene.static, scene.static_group
    bottom = p.center[:, 2] - p.half[:, 2]
    lowest = {int(g): bottom[group == g].min() for g in np.unique(group[group >= 0])}
    parts: dict[int, list] = {}
    for k in np.flatnonzero(group >= 0):
        if bottom[k] > lowest[int(group[k])] + 1.2:
            continue
        x, y, _ = p.center[k]
        if p.kind[k] == BOX:
            poly = rect(x, y, p.yaw[k], p.half[k, 0], p.half[k, 1])
        else:
            poly = Point(x, y).buffer(max(p.half[k, 0], p.half[k, 1]), 16)
        parts.setdefault(int(group[k]), []).append(poly)
    return {g: unary_union(v) for g, v in parts.items()}


def box_polygons(boxes) -> list:
    return [rect(c[0], c[1], yaw, s[0] / 2, s[1] / 2) for c, s, yaw in zip(boxes.center, boxes.size, boxes.yaw,
                                                                             strict=True)]


def overlaps(polys: list, tolerance: float = 1e-3) -> list[tuple[int, int, float]]:
    tree = STRtree(polys)
    found = []
    for i, poly in enumerate(polys):
        for j in tree.query(poly):
            if j > i:
                area = poly.intersection(polys[j]).area
                if area > tolerance:
                    found.append((i, int(j), area))
    return found


def test_no_two_objects_overlap(scenes):
    for kind, group in scenes.items():
        for scene in group:
            for t in (0.0, -1.0, -2.0):
                road_users = box_polygons(scene.ego_boxes(t))
                ego = [rect(0, 0, 0, 2.4, 1.0)]  # the ego in its own frame
                polys = road_users + (list(prop_footprints(scene).values()) if t == 0.0 else []) + ego
                assert not overlaps(polys), (kind, scene.scene_id, t, overlaps(polys)[:3])


def test_props_stand_off_the_road(scenes):
    for kind, group in scenes.items():
        for scene in group:
            road = unary_union([Polygon(q) for q in scene.roads]).buffer(-0.05)
            inside = [scene.prop_names[g] for g, poly in prop_footprints(scene).items()
                      if poly.intersection(road).area > 0.05 and scene.prop_names[g] != "trailer"]  # in lot stalls
            assert not inside, (kind, scene.scene_id, inside[:5])


def test_pedestrians_walk_where_people_walk(scenes):
    n_ped = {k: 0 for k in GENERATED}
    crossing = 0
    for kind, group in scenes.items():
        for scene in group:
            walkable = unary_union([Polygon(q) for q in scene.walkable]).buffer(1e-6)
            road = unary_union([Polygon(q) for q in scene.roads])
            for t in (0.0, -0.5, -1.0, -2.0, -3.0):
                b = scene.ego_boxes(t)
                pose = scene.ego_pose(t)  # boxes are in the ego frame at t; the areas in the world frame
                c, s = pose[0, 0], pose[1, 0]
                for x, y in b.center[b.label == PEDESTRIAN, :2]:
                    world = Point(pose[0, 3] + c * x - s * y, pose[1, 3] + s * x + c * y)
                    assert walkable.contains(world), (kind, scene.scene_id, t, world)
                    if t == 0.0:
                        n_ped[kind] += 1
                        crossing += kind in ("junction", "street", "plaza") and road.contains(world)
    assert all(n > 0 for n in n_ped.values()), n_ped
    assert crossing > 0  # some are on the roadway: on the crossings
    assert n_ped["plaza"] > n_ped["open_area"]


def test_every_road_users_heading_is_its_direction_of_travel(scenes):
    checked, turning = 0, 0
    for kind, group in scenes.items():
        for scene in group:
            dt = 0.02
            xy1, yaw1 = scene.agent_states(0.0)
            xy0, _ = scene.agent_states(-dt)
            step = xy1 - xy0
            moving = np.hypot(step[:, 0], step[:, 1]) / dt > 0.5
            travel = np.arctan2(step[moving, 1], step[moving, 0])
            err = np.abs(np.angle(np.exp(1j * (travel - yaw1[moving]))))
            assert np.all(np.rad2deg(err) < 2.0), (kind, scene.scene_id, np.rad2deg(err.max()))
            checked += int(moving.sum())
            _, yaw_before = scene.agent_states(-3.0)
            turned = np.abs(np.angle(np.exp(1j * (yaw1 - yaw_before)))) > np.deg2rad(20)
            turning += int((turned & (scene.agents.label == VEHICLE)).sum()) if kind == "junction" else 0
            # The ego too: its pose's heading is the direction it moves in.
            p0, p1 = scene.ego_pose(-dt), scene.ego_pose(0.0)
            d = p1[:2, 3] - p0[:2, 3]
            if np.hypot(*d) / dt > 0.5:
                assert abs(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - np.arctan2(p1[1, 0], p1[0, 0]))))) < 0.02
    assert checked > 200 and turning > 0


def test_vehicles_head_every_way_not_along_the_ego(scenes):
    def share_across(scene_list) -> float:
        """Share of the annotated vehicles more than 30 deg off the ego's axis (either way along it)."""
        yaw = []
        for s in scene_list:
            b = s.ego_boxes(0.0)
            seen = (b.label == VEHICLE) & (b.center[:, 0] >= 0) & (b.center[:, 0] < 120) & (np.abs(b.center[:, 1]) < 40)
            yaw.append(b.yaw[seen])
        off_axis = np.abs(np.angle(np.exp(2j * np.concatenate(yaw)))) / 2
        return float(np.mean(off_axis > np.deg2rad(30)))
    v1 = SyntheticDataset(8, split="val", num_past=0, **V1_WORLD)
    across_v1 = share_across([v1.scene(i) for i in range(8)])
    across = share_across([s for group in scenes.values() for s in group])
    assert across_v1 < 0.15 and across > 0.25, (across_v1, across)


def test_yard_vehicles_point_every_way_and_nothing_lines_them_up():
    """The yard's point (tp_plugin.data.synthetic.scenes.yard): no context gives a vehicle's heading away. Oracle:
    the vehicles' axes (yaw mod pi). Over all yard scenes they are spread evenly (each 30-degree sector holds
    8-28% of them); within a scene they do not line up: the largest share of a scene's vehicles within 10 deg
    of one axis stays low, where a lot's stall rows give most of its cars one axis."""
    def axes(kind: str, n: int) -> list[np.ndarray]:
        out = []
        for scene in (dataset(kind, n).scene(i) for i in range(n)):
            b = scene.ego_boxes(0.0)
            out.append(b.yaw[b.label == VEHICLE])
        return out

    def lined_up(groups: list[np.ndarray]) -> float:
        """Median over scenes with >= 8 vehicles of the largest share within 10 deg of one vehicle's axis."""
        share = []
        for yaw in (g for g in groups if len(g) >= 8):
            d = np.abs(np.angle(np.exp(2j * (yaw[:, None] - yaw[None, :])))) / 2
            share.append(float((d < np.deg2rad(10)).mean(axis=1).max()))
        return float(np.median(share))
    yard, lot = axes("yard", 16), axes("parking_lot", 16)
    axis = np.mod(np.concatenate(yard), np.pi)
    assert len(axis) >= 150, len(axis)
    shares = np.histogram(axis, bins=6, range=(0.0, np.pi))[0] / len(axis)
    assert shares.min() > 0.08 and shares.max() < 0.28, shares
    assert lined_up(yard) < 0.33 and lined_up(lot) > 0.45, (lined_up(yard), lined_up(lot))


def test_density_runs_from_empty_to_dense():
    ds = SyntheticDataset(60, split="train", num_past=0, sensors=[], lidar=FAST_LIDAR)
    counts = np.array([len(ds.scene(i).agents) for i in range(60)])
    assert counts.min() <= 3 and counts.max() >= 150, counts
    assert np.std(counts) / np.mean(counts) > 0.5


def test_a_kind_with_empty_share_one_has_only_the_ego():
    ds = SyntheticDataset(4, split="val", num_past=0, scenes=[{"type": "junction", "empty": 1.0}], sensors=[],
                          lidar=FAST_LIDAR)
    assert all(len(ds.scene(i).agents) == 0 for i in range(4))
    assert all(len(ds.scene(i).static) > 50 for i in range(4))  # the same world, without its road users


def test_the_ego_is_in_many_places(scenes):
    speeds = [float(s.ego.speed.speed(0.0)) for group in scenes.values() for s in group]
    assert min(speeds) == 0.0 and max(speeds) > 8.0
    # Its lateral place on the street: the distance to the road's right edge takes several values.
    right_edge = []
    for scene in scenes["street"]:
        road = unary_union([Polygon(q) for q in scene.roads])
        probe = np.linspace(0.0, -25.0, 2501)
        inside = contains_xy(road, np.zeros_like(probe), probe)
        right_edge.append(-probe[np.argmin(inside)] if not inside.all() else 25.0)
    assert np.ptp(right_edge) > 2.5, right_edge


def test_raised_sidewalks_are_seen_at_their_height():
    ds = dataset("street", 3)
    checked = 0
    for i in range(3):
        scene = ds.scene(i)
        scan, owner = ds.scan(scene, 0)
        pts = scan.points[owner < 0]
        for x, y, yaw, hx, hy, top in scene.slabs[:40]:
            c, s = np.cos(yaw), np.sin(yaw)
            dx, dy = pts[:, 0] - x, pts[:, 1] - y
            on = (np.abs(c * dx + s * dy) < hx - 0.3) & (np.abs(-s * dx + c * dy) < hy - 0.3) & (pts[:, 2] < 0.5)
            if on.sum() >= 5:
                assert abs(np.median(pts[on, 2]) - top) < 0.05
                assert 0.08 <= top <= 0.2
                checked += 1
    assert checked >= 5


def test_sloped_ground_carries_points_and_road_users():
    ds = dataset("open_area", 12)
    seen = 0
    for i in range(12):
        scene = ds.scene(i)
        g = scene.ground
        if g is None or g.grade == 0.0:
            continue
        scan, owner = ds.scan(scene, 0)
        pts = scan.points[owner < 0].astype(np.float64)
        graded = (pts[:, 0] - g.hinge[0]) * g.direction[0] + (pts[:, 1] - g.hinge[1]) * g.direction[1] > 3.0
        low = pts[graded & (np.abs(pts[:, 2] - g.height(pts[:, 0], pts[:, 1])) < 0.3)]
        assert len(low) > 50  # ground returns on the slope, at its height
        for t in (0.0, -1.0):  # the ego stays on the flat part
            pose = scene.ego_pose(t)
            assert abs(g.height(np.array([pose[0, 3]]), np.array([pose[1, 3]]))[0]) < 1e-9
        b = scene.ego_boxes(0.0)
        np.testing.assert_allclose(b.center[:, 2] - b.size[:, 2] / 2, g.height(b.center[:, 0], b.center[:, 1]),
                                   atol=1e-9)
        seen += 1
    assert seen >= 2


def test_bodies_and_clutter_are_varied_and_realistic(scenes):
    every = [s for group in scenes.values() for s in group]
    bodies = np.concatenate([s.agents.body for s in every])
    assert {"sedan", "hatchback", "suv", "van", "pickup", "cyclist", "pedestrian"} <= set(bodies.tolist())
    props = set(np.concatenate([s.prop_names for s in every]).tolist())
    assert {"bin", "bench", "bollard", "hedge", "kiosk", "tree", "pole", "building"} <= props, props
    sizes = {k: np.concatenate([s.agents.size[s.agents.label == k] for s in every]) for k in range(3)}
    np.testing.assert_allclose(np.median(sizes[VEHICLE], 0), [4.6, 1.85, 1.55], atol=0.35)
    np.testing.assert_allclose(np.median(sizes[VULNERABLE], 0), [1.85, 0.72, 1.6], atol=0.3)
    np.testing.assert_allclose(np.median(sizes[PEDESTRIAN], 0), [0.7, 0.7, 1.72], atol=0.15)
    assert np.mean(sizes[VEHICLE][:, 0] > 9.0) < 0.12


def test_every_solid_of_a_road_user_lies_in_its_box(scenes):
    for group in scenes.values():
        for scene in group:
            a = scene.agents
            shape = a.shape
            own = a.size[shape.instance]
            c, s = np.abs(np.cos(shape.yaw)), np.abs(np.sin(shape.yaw))
            hx, hy = shape.half[:, 0], shape.half[:, 1]
            box = shape.kind == BOX
            round_ = shape.kind == CYLINDER
            # Half extents along the object's x and y: a turned box, a circle, a turned ellipse.
            ex = np.where(box, c * hx + s * hy, np.where(round_, hx, np.hypot(hx * c, hy * s)))
            ey = np.where(box, s * hx + c * hy, np.where(round_, hx, np.hypot(hx * s, hy * c)))
            reach_x, reach_y = np.abs(shape.center[:, 0]) + ex, np.abs(shape.center[:, 1]) + ey
            top = shape.center[:, 2] + shape.half[:, 2]
            assert np.all(reach_x <= own[:, 0] / 2 + 0.02) and np.all(reach_y <= own[:, 1] / 2 + 0.02)
            assert np.all(top <= own[:, 2] + 0.02) and np.all(shape.center[:, 2] - shape.half[:, 2] >= -1e-9)


def test_scenes_are_deterministic_and_the_same_for_any_history():
    short = dataset("junction", 3)
    long_ = SyntheticDataset(3, split="val", num_past=50, scenes=[{"type": "junction"}], sensors=[], lidar=FAST_LIDAR)
    for i in range(3):
        a, b, again = short.scene(i), long_.scene(i), short.scene(i)
        for t in (0.0, -0.3):
            pa, pb = a.ego_primitives(t), b.ego_primitives(t)
            assert np.array_equal(pa.center, pb.center) and np.array_equal(pa.yaw, pb.yaw)
            assert np.array_equal(a.ego_boxes(t).center, b.ego_boxes(t).center)
        assert np.array_equal(a.ego_primitives(0.0).center, again.ego_primitives(0.0).center)
    other = SyntheticDataset(3, split="val", seed=1, num_past=3, scenes=[{"type": "junction"}], sensors=[],
                             lidar=FAST_LIDAR)
    assert not np.array_equal(other.scene(0).static.center[:50], short.scene(0).static.center[:50])
