"""The renderer against closed-form answers (ramp textures make bilinear sampling exact)."""
import numpy as np
import pytest

from zole.data.render import object_layer, plane_layer, render_stereo, render_view


def ramp_texture(rows, cols):
    """Texture whose channel 0 is the raster column p, channel 1 the row q, channel 2 = 7."""
    p = np.broadcast_to(np.arange(cols, dtype=np.float32)[None], (rows, cols))
    q = np.broadcast_to(np.arange(rows, dtype=np.float32)[:, None], (rows, cols))
    return np.stack([p, q, np.full((rows, cols), 7.0, np.float32)], axis=2)


@pytest.mark.parametrize("a, b, c", [(2.5, 0.0, 0.0), (3.25, 0.12, -0.05), (1.7, -0.2, 0.1)])
def test_slanted_plane_right_view_is_exact(a, b, c):
    """Right pixel (xr, y) must show the surface point x_left with x_left - d(x_left, y) = xr,
    checked through the FORWARD relation (the renderer inverts it)."""
    height, width, origin = 20, 40, -10.0
    layer = plane_layer(a, b, c, 20.0, 10.0, origin, origin, texture=ramp_texture(60, 120))
    pair = render_stereo([layer], height, width)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    np.testing.assert_allclose(pair.left[:, :, 0], xs - origin, atol=1e-3)
    np.testing.assert_allclose(pair.disp, a + b * (xs - 20) + c * (ys - 10), atol=1e-4)
    x_left = pair.right[:, :, 0] + origin
    forward = x_left - (a + b * (x_left - 20) + c * (ys - 10))
    np.testing.assert_allclose(forward, xs, atol=0.02)  # cv2.remap keeps 1/32 px of position
    assert np.abs(np.round(x_left - xs) - (x_left - xs)).max() > 0.2  # sub-pixel, not a shift


def test_nearer_object_occludes_in_both_views():
    height, width = 24, 48
    background = plane_layer(1.0, 0.0, 0.0, 0.0, 0.0, -4, -4,
                             texture=np.zeros((40, 80, 3), np.float32))
    mask = np.zeros((13, 13), np.float32)
    mask[2:11, 2:11] = 1.0   # a 9 x 9 square around the raster centre
    square = object_layer(24.0, 12.0, 6.0, 0.0, 6.0, (0.0, 0.0), mask,
                          texture=np.full((13, 13, 3), 200.0, np.float32))
    pair = render_stereo([background, square], height, width, with_occlusion=True)
    inside_left = pair.left[:, :, 0] > 100
    inside_right = pair.right[:, :, 0] > 100
    rows, cols = np.nonzero(inside_left)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (8, 16, 20, 28)
    rows, cols = np.nonzero(inside_right)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (8, 16, 14, 22)  # shifted by 6
    assert np.all(pair.disp[inside_left] == 6.0) and np.all(pair.disp[~inside_left] == 1.0)
    # background seen at left x maps to right x - 1; hidden there when x - 1 falls in 14..22,
    # i.e. x in 15..23, except where the square itself is (x >= 20) -> background x 15..19
    expected = np.zeros((height, width), bool)
    expected[8:17, 15:20] = True
    np.testing.assert_array_equal(pair.occluded, expected)
    np.testing.assert_array_equal(pair.out_of_frame[:, 0], np.ones(height, bool))
    assert not pair.out_of_frame[:, 1:].any()


def test_uncovered_pixels_and_impossible_slope_are_refused():
    mask = np.ones((9, 9), np.float32)
    with pytest.raises(ValueError, match="uncovered"):
        render_view([object_layer(4, 4, 4.0, 0.0, 1.0, (0, 0), mask)], 10, 10, "left",
                    with_colour=False)
    with pytest.raises(ValueError, match=r"\|b\| < 1"):
        plane_layer(1.0, 1.0, 0.0, 0, 0, 0, 0)


@pytest.mark.parametrize("curvature", [(0.02, 0.0, 0.01), (-0.015, 0.01, 0.02), (0.0, 0.0, -0.03)])
def test_curved_patch_right_view_is_exact(curvature):
    """A curved patch (quadratic disparity): each right pixel shows the surface point x_left
    with x_left - d(x_left, y) = xr, checked through the forward relation."""
    height, width, radius = 24, 48, 10.0
    size = 2 * int(radius) + 3
    centre = (size - 1) / 2
    mask = np.ones((size, size), np.float32)
    patch = object_layer(24.0, 12.0, radius, 0.0, 6.0, (0.1, -0.05), mask,
                         texture=ramp_texture(size + 20, size + 20), curvature=curvature)
    patch.texture_origin = (-10, -10)
    background = plane_layer(0.5, 0.0, 0.0, 0.0, 0.0, -4, -4,
                             texture=np.full((40, 100, 3), -50.0, np.float32))
    pair = render_stereo([background, patch], height, width)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    kxx, kxy, kyy = curvature
    u, v = xs - 24.0, ys - 12.0
    on_patch = pair.left[:, :, 2] > 0
    expected = 6.0 + 0.1 * u - 0.05 * v + 0.5 * (kxx * u * u + 2 * kxy * u * v + kyy * v * v)
    np.testing.assert_allclose(pair.disp[on_patch], expected[on_patch], atol=1e-4)
    seen = pair.right[:, :, 2] > 0
    # raster column p = x_left - cx + centre (angle 0), texture from raster column -10
    x_left = pair.right[:, :, 0] - 10 + 24.0 - centre
    forward = x_left - patch.disparity(x_left, ys)
    np.testing.assert_allclose(forward[seen], xs[seen], atol=0.03)
    assert seen.sum() > 150 and not np.allclose(curvature, 0)


def test_folding_curved_patch_is_refused():
    mask = np.ones((23, 23), np.float32)
    with pytest.raises(ValueError, match="folds"):
        object_layer(4, 4, 10.0, 0.0, 1.0, (0.5, 0), mask, curvature=(0.06, 0.0, 0.0))
