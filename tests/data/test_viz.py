"""BEV pictures: real PNGs with the class colours, correct rasterization and outlines, atomic writes."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tp_plugin.data import Boxes, Scan, pose_from_xy_yaw
from tp_plugin.viz import CLASS_COLORS, MAX_RINGS, bev_raster, box_corners, render_bev, render_frame, ring_radii


def colour_pixels(img: np.ndarray, hex_colour: str, tol: int = 40) -> int:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img[..., :3].astype(int) - rgb).sum(-1) < tol).sum())


def test_frame_png_decodes_and_shows_points_boxes_and_class_colours(fast_ds, tmp_path):
    def classes_near(i):  # cheap: scene layout only, no ray casting
        b = fast_ds.scene(i).ego_boxes(0.0)
        near = (b.center[:, 0] > 0) & (b.center[:, 0] < 60) & (np.abs(b.center[:, 1]) < 30)
        return set(b.label[near].tolist())

    frame = fast_ds[next(i for i in range(len(fast_ds)) if classes_near(i) == {0, 1, 2})]
    pred = frame.boxes.select(np.arange(len(frame.boxes)) % 2 == 0)
    pred = Boxes(pred.center + 0.5, pred.size, pred.yaw + 0.1, pred.label, score=np.full(len(pred), 0.8))
    out = render_frame(tmp_path / "frame.png", frame, pred=pred, color_by="age")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(out) as im:
        im.verify()
    with Image.open(out) as im:
        img = np.asarray(im.convert("RGB"))
    assert img.shape[0] > 500 and img.shape[1] > 1000
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 30  # not a blank canvas
    dark = (img.sum(-1) < 200).sum()
    assert dark > 5000  # points were drawn
    for name, colour in CLASS_COLORS.items():
        assert colour_pixels(img, colour) > 20, name
    assert out.stat().st_size < 300_000
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]  # no temp file left behind


def test_raster_puts_points_where_they_belong_and_moves_past_scans():
    key = Scan(np.array([[10.05, 0.05, 1.5, 0.5], [10.05, 0.07, 0.2, 0.5], [200.0, 0.0, 1.0, 0.5]]), 1.0,
               pose_from_xy_yaw(1.0, 0.0, 0.0))
    past = Scan(np.array([[10.05, 0.05, 0.3, 0.5], [20.05, 5.05, 2.0, 0.5]]), 0.9, pose_from_xy_yaw(0.0, 0.0, 0.0))
    h = bev_raster(key, [past], (0.0, 40.0), (-10.0, 10.0), 0.1, "height")
    assert h.shape == (200, 400)
    assert h[100, 100] == pytest.approx(1.5)  # the highest point of the cell (x 10.0-10.1, y 0.0-0.1)
    # The past scan's ego was 1 m behind: its (20.05, 5.05) is (19.05, 5.05) now.
    assert h[150, 190] == pytest.approx(2.0)
    assert h[100, 90] == pytest.approx(0.3)
    assert np.isfinite(h).sum() == 3  # the point at 200 m is outside the view
    age = bev_raster(key, [past], (0.0, 40.0), (-10.0, 10.0), 0.1, "age")
    assert age[100, 100] == 0 and age[150, 190] == 1


def test_box_outlines_match_shapely():
    import shapely.geometry as shapely
    boxes = Boxes([[5.0, 2.0, 0.8], [40.0, -3.0, 0.9]], [[4.5, 1.9, 1.6], [0.7, 0.7, 1.75]], [0.4, -2.0], [0, 2])
    for k, ring in enumerate(box_corners(boxes)):
        poly = shapely.Polygon(ring)
        assert poly.is_valid and poly.area == pytest.approx(boxes.size[k, 0] * boxes.size[k, 1])
        assert poly.centroid.x == pytest.approx(boxes.center[k, 0])
        assert poly.centroid.y == pytest.approx(boxes.center[k, 1])
        front = (ring[0] + ring[1]) / 2 - boxes.center[k, :2]
        assert np.arctan2(front[1], front[0]) == pytest.approx(boxes.yaw[k])


def test_bad_requests(tmp_path):
    key = Scan(np.zeros((1, 4)), 0.0, np.eye(4))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        render_bev(tmp_path / "missing" / "x.png", key)
    with pytest.raises(ValueError, match="color_by"):
        render_bev(tmp_path / "x.png", key, color_by="speed")
    with pytest.raises(ValueError, match="bad view"):
        render_bev(tmp_path / "x.png", key, x_range=(5.0, 0.0))
    assert list(tmp_path.iterdir()) == []


def test_range_rings_cross_the_view_and_stay_few():
    np.testing.assert_array_equal(ring_radii((-10.0, 120.0), (-40.0, 40.0), 25.0), [25, 50, 75, 100, 125])
    np.testing.assert_array_equal(ring_radii((-200.0, -100.0), (50.0, 60.0), 25.0), [125, 150, 175, 200])
    for x_range, y_range in [((0.0, 1e7), (-40.0, 40.0)), ((0.0, 1.0), (-1000.0, 1000.0)), ((5e5, 5e5 + 3), (0, 1))]:
        radii = ring_radii(x_range, y_range, 25.0)
        corners = np.array([[x, y] for x in x_range for y in y_range])
        far, near = np.hypot(*corners.T).max(), 0.0 if x_range[0] <= 0 <= x_range[1] else x_range[0]
        assert 0 < len(radii) <= MAX_RINGS + 1 and radii.min() >= near - 1e-6 and radii.max() <= far + 1e-6
    assert len(ring_radii((0.0, 1.0), (0.0, 1.0), 0.0)) == 0


def test_huge_or_thin_views_render_at_bounded_size(tmp_path):
    key = Scan(np.array([[10.0, 0.0, 1.0, 0.5], [5e5, 10.0, 1.0, 0.5]], np.float32), 0.0, np.eye(4))
    for x_range, y_range in [((0.0, 1e6), (-40.0, 40.0)), ((0.0, 1.0), (-1000.0, 1000.0))]:
        out = render_bev(tmp_path / "x.png", key, x_range=x_range, y_range=y_range)
        width, height = Image.open(out).size
        assert 500 < width < 3000 and 100 < height < 7000, (x_range, y_range, width, height)
    with pytest.raises(ValueError, match="bad view"):
        render_bev(tmp_path / "x.png", key, x_range=(0.0, float("inf")))
