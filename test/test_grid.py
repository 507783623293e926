import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec


def test_paper_default_shape():
    g = GridSpec()
    assert g.shape == (128, 128, 15)
    assert g.bev_shape == (128, 128)
    assert g.num_voxels == 245_760


def test_point_to_index_by_hand():
    g = GridSpec()
    # (10.2 - 0) / 0.4 = 25.5 -> 25; (-3.0 + 25.6) / 0.4 = 56.5 -> 56; (0.1 + 3) / 0.4 = 7.75 -> 7
    idx = g.point_to_index(np.array([[10.2, -3.0, 0.1]]))
    assert idx.tolist() == [[25, 56, 7]]
    c = g.index_to_center(idx)
    np.testing.assert_allclose(c, [[10.2, -3.0, -0.0]], atol=1e-9)


def test_in_bounds_is_max_exclusive():
    g = GridSpec()
    pts = np.array([[0.0, -25.6, -3.0], [51.2, 0, 0], [51.19, 25.59, 2.99], [-0.01, 0, 0]])
    assert g.in_bounds(pts).tolist() == [True, False, True, False]


def test_voxel_centers_round_trip():
    g = GridSpec(x_range=(0, 2.0), y_range=(-1, 1.0), z_range=(0, 1.2), voxel_size=0.4)
    assert g.shape == (5, 5, 3)
    centers = g.voxel_centers().reshape(-1, 3)
    idx = g.point_to_index(centers)
    expected = np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1).reshape(-1, 3)
    assert (idx == expected).all()


def test_normalize_edges():
    g = GridSpec()
    n = g.normalize(np.array([[0.0, -25.6, -3.0], [51.2, 25.6, 3.0]]))
    np.testing.assert_allclose(n, [[-1, -1, -1], [1, 1, 1]], atol=1e-6)


def test_bad_specs_raise_clear_errors():
    with pytest.raises(RollsError, match="whole number"):
        GridSpec(x_range=(0, 1.0), voxel_size=0.3)
    with pytest.raises(RollsError, match="min < max"):
        GridSpec(z_range=(3, -3))
    with pytest.raises(RollsError, match="unknown keys"):
        GridSpec.from_dict({"voxel": 0.4})


def test_dict_round_trip():
    g = GridSpec(voxel_size=(0.4, 0.4, 0.2), z_range=(-3, 3))
    assert GridSpec.from_dict(g.to_dict()) == g
