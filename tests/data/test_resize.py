"""The one resize of the data layer on hand-made inputs: depth blocks, edges, nearest picks."""

from __future__ import annotations

import numpy as np

from sgtool.data.resize import downscale_depth, nearest_resize


def test_depth_block_mean_drops_edges_and_mostly_invalid_blocks():
    d = np.zeros((4, 6), np.float32)
    d[0:2, 0:2] = [[1.0, 1.02], [1.01, 0.99]]  # smooth block: mean 1.005
    d[0:2, 2:4] = [[1.0, 1.0], [2.0, 2.0]]  # spans a depth edge: invalid
    d[0:2, 4:6] = [[1.0, 0.0], [0.0, 0.0]]  # 1 of 4 valid: invalid
    d[2:4, 0:2] = [[2.0, 2.0], [2.0, 0.0]]  # 3 of 4 valid: mean of the valid ones
    out = downscale_depth(d, 3, 2)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_allclose(out, [[1.005, 0, 0], [2.0, 0, 0]], rtol=1e-6)


def test_depth_at_non_integer_factors_is_nearest_and_same_size_is_untouched():
    d = np.arange(30, dtype=np.float32).reshape(5, 6) + 1
    np.testing.assert_array_equal(downscale_depth(d, 4, 3), nearest_resize(d, 4, 3))
    assert np.isin(downscale_depth(d, 4, 3), d).all()
    assert downscale_depth(d, 6, 5) is d


def test_nearest_reads_the_source_pixel_under_each_destination_centre():
    img = np.arange(10 * 9).reshape(10, 9)
    out = nearest_resize(img, 3, 4)  # centres at x = 1.5, 4.5, 7.5 and y = 1.25, 3.75, ...
    np.testing.assert_array_equal(out, img[np.ix_([1, 3, 6, 8], [1, 4, 7])])
