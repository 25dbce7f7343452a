"""Shape masks: thin structures are as thin as asked and stay inside their circle."""
import numpy as np
import pytest

from zole.data.shapes import thin_mask


@pytest.mark.parametrize("thickness, bends", [(1.5, 0), (3.0, 1), (5.0, 2)])
def test_thin_mask_width_and_extent(thickness, bends):
    rng = np.random.default_rng(3)
    radius = 30.0
    size = 2 * int(radius) + 3
    mask = thin_mask(rng, size, radius, thickness, bends)
    inside = mask >= 0.5
    centre = (size - 1) / 2
    ys, xs = np.nonzero(inside)
    assert np.hypot(xs - centre, ys - centre).max() <= radius
    # area / length ~ thickness: the stroke is long (>= 0.6 of the diameter) and thin
    length = max(xs.max() - xs.min(), ys.max() - ys.min())
    assert length >= 0.6 * radius
    assert 0.5 * thickness <= inside.sum() / length <= 2.5 * thickness + 1


def test_thin_mask_refuses_a_stroke_wider_than_its_radius():
    with pytest.raises(ValueError, match="thickness"):
        thin_mask(np.random.default_rng(0), 13, 5.0, 6.0)
