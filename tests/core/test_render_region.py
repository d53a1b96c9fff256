"""The render border of a preview frame: shadow bounds on exact geometry, and the border's fall-backs."""
import numpy as np
import pytest

from core.fitting_cluster import box_corners
from core.render_region import (AMBIENT_REACH, Catcher, Light, border_from_view, catcher_from_mesh,
                                 hidden_behind, influence_points)

FLOOR = Catcher(np.array([0.0, 0.0, 1.0]), 0.0)
LO, HI = np.array([-0.1, -0.1, 0.5]), np.array([0.1, 0.1, 0.7])  # a 20 cm box hovering half a metre up


def _bounds(points):
    return points.min(axis=0), points.max(axis=0)


def test_box_corners_span_the_box():
    corners = box_corners(LO, HI)
    assert corners.shape == (8, 3)
    assert np.allclose(_bounds(corners), (LO, HI))
    assert len({tuple(c) for c in corners}) == 8


def test_a_sun_overhead_casts_the_footprint():
    points = influence_points([(LO, HI)], [Light(direction=np.array([0.0, 0, -1]))], [FLOOR])
    on_floor = points[np.abs(points[:, 2]) < 1e-9]
    lo, hi = _bounds(on_floor)
    # the ambient footprint is out of reach (the box is 2.5 sizes up: within AMBIENT_HEIGHT, grown)
    reach = AMBIENT_REACH * 0.2 + 0.5
    assert np.allclose(lo[:2], LO[:2] - reach) and np.allclose(hi[:2], HI[:2] + reach)


def test_a_slanted_sun_casts_the_exact_shadow_extent():
    direction = np.array([1.0, 0.0, -1.0]) / np.sqrt(2)  # 45°: a shadow shifted by each corner's height
    far = [(LO + [0, 0, 2], HI + [0, 0, 2])]  # too high for an ambient footprint
    points = influence_points(far, [Light(direction=direction)], [FLOOR])
    on_floor = points[np.abs(points[:, 2]) < 1e-9]
    lo, hi = _bounds(on_floor)
    assert np.allclose(lo, [LO[0] + 2.5, LO[1], 0]) and np.allclose(hi, [HI[0] + 2.7, HI[1], 0])


def test_every_shadow_ray_of_a_soft_sun_lands_inside_the_bound():
    rng = np.random.default_rng(3)
    spread = np.radians(8.0)
    axis = np.array([0.3, -0.2, -1.0])
    axis /= np.linalg.norm(axis)
    boxes = [(LO + [0, 0, 2], HI + [0, 0, 2])]
    points = influence_points(boxes, [Light(direction=axis, spread_rad=spread)], [FLOOR])
    lo, hi = _bounds(points[np.abs(points[:, 2]) < 1e-9])
    surface = rng.uniform(boxes[0][0], boxes[0][1], (2000, 3))
    tilt = rng.normal(size=(2000, 3))
    tilt -= (tilt @ axis)[:, None] * axis
    tilt *= (np.tan(spread / 2) * rng.uniform(0, 1, 2000) / np.linalg.norm(tilt, axis=1))[:, None]
    rays = axis + tilt  # directions inside the sun's cone
    hits = surface - (surface[:, 2] / rays[:, 2])[:, None] * rays
    assert np.all(hits[:, :2] >= lo[:2] - 1e-9) and np.all(hits[:, :2] <= hi[:2] + 1e-9)


def test_a_point_light_casts_a_magnified_shadow():
    light = Light(position=np.array([0.0, 0.0, 2.2]))
    boxes = [(LO + [0, 0, 1.0], HI + [0, 0, 1.0])]  # top at 1.7 m: 0.5 m under the lamp
    points = influence_points(boxes, [light], [FLOOR])
    on_floor = points[np.abs(points[:, 2]) < 1e-9]
    # the top corners (0.5 m below the light, 2.2 m above the floor) spread by 2.2 / 0.5
    assert np.allclose(_bounds(on_floor)[1][:2], HI[:2] * 2.2 / 0.5)


def test_a_catcher_the_light_does_not_reach_gets_no_shadow():
    ceiling = Catcher(np.array([0.0, 0.0, 1.0]), -3.0)  # z = 3, above the box: a sun shining down never hits it
    points = influence_points([(LO, HI)], [Light(direction=np.array([0.0, 0, -1]))], [ceiling])
    assert not np.any(np.isclose(points[:, 2], 3.0))


def test_a_grazing_light_gives_the_whole_frame():
    assert influence_points([(LO, HI)], [Light(direction=np.array([1.0, 0, 0]))], [FLOOR]) is None


def test_no_boxes_give_no_points():
    assert influence_points([], [Light(direction=np.array([0.0, 0, -1]))], [FLOOR]).shape == (0, 3)


@pytest.mark.parametrize("view, expected", [
    ([[0.4, 0.5, 1.0], [0.6, 0.7, 2.0]], (0.38, 0.62, 0.48, 0.72)),
    ([[-0.5, 0.5, 1.0], [1.5, 0.55, 2.0]], (0.0, 1.0, 0.48, 0.57)),
    ([[1.2, 0.5, 1.0], [1.4, 0.6, 2.0]], (0.98, 1.0, 0.48, 0.62)),  # off the right edge: a sliver
])
def test_border_pads_and_clamps(view, expected):
    assert np.allclose(border_from_view(np.array(view)), expected)


def test_border_falls_back_to_the_whole_frame():
    assert border_from_view(np.array([[0.5, 0.5, 1.0], [0.5, 0.5, -0.1]])) is None  # behind the camera
    assert border_from_view(np.array([[0.05, 0.05, 1.0], [0.95, 0.95, 1.0]])) is None  # most of the frame
    lo_x, hi_x, lo_y, hi_y = border_from_view(np.zeros((0, 3)))
    assert hi_x - lo_x <= 0.02 + 1e-12 and hi_y - lo_y <= 0.02 + 1e-12


def _table(half=0.5, height=0.75):
    verts = np.array([[-half, -half, height], [half, -half, height], [half, half, height], [-half, half, height]])
    return verts, [[0, 1, 2, 3]]


def test_a_flat_convex_mesh_makes_a_catcher_with_its_outline():
    catcher = catcher_from_mesh(*_table())
    assert abs(abs(catcher.normal[2]) - 1) < 1e-9 and abs(catcher.normal @ [0, 0, 0.75] + catcher.offset) < 1e-9
    assert len(catcher.outline) == 4
    ell = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float)
    concave = catcher_from_mesh(ell, [[0, 1, 2, 3], [0, 3, 4, 5]])
    assert concave is not None and concave.outline is None  # an L hides nothing: its hull would over-hide
    bent = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.2], [0, 1, 0]], float)
    assert catcher_from_mesh(bent, [[0, 1, 2, 3]]) is None


def test_a_concave_single_face_hides_nothing():
    """The planes' outlines are one n-gon each, often concave: its area, not its fan's, decides."""
    u_shape = np.array([[0, 0, 0], [3, 0, 0], [3, 2, 0], [2, 2, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float)
    assert catcher_from_mesh(u_shape, [list(range(8))]).outline is None  # its fan from any corner overlaps itself


def test_a_table_top_hides_the_floor_under_it_from_above():
    table = catcher_from_mesh(*_table())
    eye = np.array([0.0, -1.0, 1.8])
    under = np.array([[0.1, 0.1, 0.0], [-0.2, 0.2, 0.0]])
    assert hidden_behind(under, eye, table)
    assert not hidden_behind(under + [0, 0, 1.0], eye, table)  # above the top: in front of it
    assert not hidden_behind(np.vstack([under, [[0.0, -0.9, 0.0]]]), eye, table)  # one point seen past the edge
    assert not hidden_behind(under, eye, Catcher(table.normal, table.offset))  # no outline: hides nothing


def test_a_shadow_under_the_table_is_left_out_of_the_region():
    """A ball on a table, the sun straight down: its floor shadow lies under the top, which hides it."""
    table = catcher_from_mesh(*_table())
    sun = [Light(direction=np.array([0.0, 0, -1]))]
    ball = [(np.array([-0.05, -0.05, 0.75]), np.array([0.05, 0.05, 0.85]))]
    eye = np.array([0.0, -0.8, 2.0])  # looking down onto the top
    seen = influence_points(ball, sun, [FLOOR, table], eye)
    assert not np.any(np.isclose(seen[:, 2], 0.0))
    assert np.any(np.isclose(influence_points(ball, sun, [FLOOR, table])[:, 2], 0.0))
    low_eye = np.array([0.0, -3.0, 0.2])  # under the table's edge: the floor beneath it is in view
    assert np.any(np.isclose(influence_points(ball, sun, [FLOOR, table], low_eye)[:, 2], 0.0))
