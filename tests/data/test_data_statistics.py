"""disparity_histogram on maps whose answer is known."""
import numpy as np
import pytest

from zole.data.statistics import disparity_histogram


def test_shares_beyond_and_nan():
    maps = [np.array([[0.5, 1.5, np.nan], [2.5, 9.0, 3.0]]), np.array([[1.0, 1.2]])]
    hist = disparity_histogram(maps, [0, 1, 2, 3])
    assert hist.pixels == 7
    np.testing.assert_allclose(hist.share, [1 / 7, 3 / 7, 1 / 7])
    assert hist.beyond == pytest.approx(2 / 7)  # 3.0 and 9.0: at or above the last edge
    assert hist.mean == pytest.approx(np.mean([0.5, 1.5, 2.5, 9.0, 3.0, 1.0, 1.2]))
    assert "| 1-2 | 42.9% |" in hist.markdown()


def test_refuses_missing_ground_truth_and_bad_edges():
    with pytest.raises(ValueError, match="ground truth"):
        disparity_histogram([None], [0, 1])
    with pytest.raises(ValueError, match="edges"):
        disparity_histogram([np.ones((2, 2))], [1, 0])
    with pytest.raises(ValueError, match="valid"):
        disparity_histogram([np.full((2, 2), np.nan)], [0, 1])
