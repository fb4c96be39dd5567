"""Pictures follow the radiological conventions and show vessels as contrast."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from endonav.vessel_builder.regions import Interval, TaskRegion
from endonav.vessel_builder.render import (
    BACKGROUND,
    FINISH_COLOUR,
    START_COLOUR,
    angiogram,
    project,
    render_patient,
)
from endonav.vessel_builder.tree import CoordinateFrame, VesselTree

LPS = CoordinateFrame.standard("LPS")
# Rotated like the stEVE benchmark: head towards file -x.
ROTATED = CoordinateFrame("LPS", superior=(-1.0, 0.0, 0.0), left=(0.0, 1.0, 0.0),
                          anterior=(0.0, 0.0, -1.0))


def to_file(frame, patient_points):
    """File coordinates of points given as (superior, left, anterior) patient coordinates."""
    return np.asarray(patient_points, dtype=float) @ frame.matrix()


def t_tree(frame, side_radius=6.0, labels=("aorta", "other")):
    """A vertical trunk on the midline and one branch running to the patient's LEFT."""
    n = 101
    trunk = to_file(frame, np.stack([np.linspace(0, 200, n), np.zeros(n), np.zeros(n)], 1))
    m = 41
    side = to_file(frame, np.stack([np.full(m, 200.0), np.linspace(0, 80, m), np.zeros(m)], 1))
    upper = to_file(frame, np.stack([np.linspace(200, 300, 51), np.zeros(51), np.zeros(51)], 1))
    return VesselTree.from_rooted_polylines(
        [("trunk", labels[0], trunk, np.full(n, 8.0), None),
         ("upper", labels[0], upper, np.full(51, 8.0), "trunk"),
         ("side", labels[1], side, np.full(m, side_radius), "trunk")], frame=frame, name="T")


def axes_pixels(png):
    """The picture inside the figure's dark frame, as luminance in [0, 1], and its RGB."""
    rgb = imread(png)[..., :3]
    frame_colour = rgb[0, 0]
    inside = np.any(np.abs(rgb - frame_colour) > 0.02, axis=2)
    rows, cols = np.flatnonzero(inside.any(1)), np.flatnonzero(inside.any(0))
    rgb = rgb[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    return rgb.mean(axis=2), rgb


def test_ap_puts_the_head_up_and_the_patients_left_on_the_image_right():
    for frame in (LPS, ROTATED):
        u, v = project(to_file(frame, [[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]]), frame)
        assert v[1] - v[0] == pytest.approx(10)  # superior is image up
        assert u[2] - u[0] == pytest.approx(10)  # patient's left is image right
        assert u[3] == pytest.approx(u[0]) and v[3] == pytest.approx(v[0])  # depth is lost


def test_lateral_is_lao_90_and_shows_the_patient_facing_image_left():
    u, v = project(to_file(ROTATED, [[0, 0, 0], [0, 0, 10], [5, 0, 0]]), ROTATED, "LAT")
    assert u[1] - u[0] == pytest.approx(-10)  # anterior to the image left
    assert v[2] - v[0] == pytest.approx(5)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(project(pts, ROTATED, "LAT"), project(pts, ROTATED, (90, 0)),
                               atol=1e-12)
    np.testing.assert_allclose(project(pts, ROTATED, "AP"), project(pts, ROTATED, (0, 0)))
    # a cranial tilt foreshortens the head-foot axis by cos(tilt)
    u, v = project(to_file(ROTATED, [[0, 0, 0], [10, 0, 0]]), ROTATED, (0, 30))
    assert v[1] - v[0] == pytest.approx(10 * np.cos(np.radians(30)))
    with pytest.raises(ValueError, match="view must be"):
        project(pts, ROTATED, "PA")


def test_the_angiogram_is_dark_on_the_vessels_and_background_far_away():
    tree = t_tree(ROTATED)
    image, (u0, u1, v0, v1) = angiogram(tree, size_px=300)
    px = (u1 - u0) / image.shape[1]

    def at(p):
        u, v = project(p, tree.frame)
        return image[int((v1 - v) / px), int((u - u0) / px)]

    trunk_mid = tree.branch("trunk").point_at(100.0)
    assert at(trunk_mid) == pytest.approx(BACKGROUND * np.exp(-0.055 * 16), rel=0.05)
    assert at(trunk_mid + to_file(ROTATED, [0, 40, 0])) == pytest.approx(BACKGROUND)
    assert image[0, 0] == pytest.approx(BACKGROUND)


def test_vessels_overlapping_in_projection_look_denser_but_a_bifurcation_does_not():
    # two vessels crossing at different depths: the crossing transmits less than either
    n = 81
    a = to_file(LPS, np.stack([np.linspace(-40, 40, n), np.zeros(n), np.full(n, 20.0)], 1))
    b = to_file(LPS, np.stack([np.zeros(n), np.linspace(-40, 40, n), np.full(n, -20.0)], 1))
    stem = to_file(LPS, [[-60, 0, 0], [-40, 0, 20]])
    stem2 = to_file(LPS, [[-40, 0, 20], [-40, -40, -20]])
    tree = VesselTree.from_rooted_polylines(
        [("stem", "other", stem, [5.0, 5.0], None), ("a", "other", a, np.full(n, 5.0), "stem"),
         ("link", "other", stem2, [5.0, 5.0], "stem"),
         ("b", "other", np.vstack([stem2[-1], b]), np.full(n + 1, 5.0), "link")], frame=LPS)
    image, (u0, u1, v0, v1) = angiogram(tree, size_px=400)
    px = (u1 - u0) / image.shape[1]

    def at(patient_point):
        u, v = project(to_file(LPS, patient_point), LPS)
        return image[int((v1 - v) / px), int((u - u0) / px)]

    one = at([20, 0, 0])
    assert at([0, 0, 0]) < 0.8 * one  # the crossing: two chords add up
    # where stem, a and link meet (one lumen), no darker than a single vessel of that size
    assert at([-40, 0, 20]) > 0.95 * one


def test_a_branch_to_the_patients_left_shows_on_the_image_right(tmp_path):
    for k, frame in enumerate((LPS, ROTATED)):
        png = render_patient(t_tree(frame, labels=("other", "other")), tmp_path / f"t{k}.png",
                             size_px=400)
        lum, rgb = axes_pixels(png)
        grey = np.ptp(rgb, axis=2) < 0.05
        h = lum.shape[0]
        band = slice(int(0.12 * h), int(0.88 * h))  # clear of the title and the scale bar
        dark = (lum < 0.5) & grey
        cols = np.flatnonzero(dark[band].sum(0) > 0)
        trunk_col = int(np.argmax(dark[band].sum(0)))
        right = (cols > trunk_col + 10).sum()
        left = (cols < trunk_col - 10).sum()
        assert right > 40 and left == 0, (right, left)


def test_the_png_marks_task_regions_in_two_colours(tmp_path):
    tree = t_tree(ROTATED, labels=("aorta", "LCCA"))
    regions = {"A2L": TaskRegion("A2L", start=(Interval("trunk", 100.0, 180.0),),
                                 finish=(Interval("side", 30.0, 70.0),))}
    devices = [tree.branch("trunk").point_at(np.linspace(0, 150, 30))]
    png = render_patient(tree, tmp_path / "r.png", regions=regions, view="AP", devices=devices,
                         size_px=400)
    _, rgb = axes_pixels(png)

    def share(colour):
        c = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)]) / 255
        return np.mean(np.all(np.abs(rgb - c) < 0.08, axis=2))

    assert share(START_COLOUR) > 1e-3 and share(FINISH_COLOUR) > 1e-3
    for view in ("LAT", (30, 15)):
        assert render_patient(tree, tmp_path / "v.png", regions=regions, view=view,
                              size_px=300).stat().st_size > 1000
