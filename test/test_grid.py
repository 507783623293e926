import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec


def test_paper_default_shape():
    g = GridSpec()
    assert g.shape == (128, 128, 15)
    assert g.bev_shape == (128, 128)
    assert g.num_voxels == 245_760


def test_default_is_the_ground_aligned_base_frame():
    g = GridSpec()
    assert g.frame_id == "base_footprint" and g.ground_aligned
    assert g.z_range == (-0.2, 5.8) and g.height_origin == 0.0  # heights are metres above the ground
    # the ground plane z = 0 lies mid-layer 0, [-0.2, 0.2): (0 + 0.2) / 0.4 = 0.5 -> 0; 0.25 m up: 1.125 -> 1
    assert g.point_to_index(np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.25]]))[:, 2].tolist() == [0, 1]
    assert "ground-aligned" in g.frame_description


def test_record_without_ground_aligned_is_the_legacy_sensor_frame():
    old = {"x_range": [0.0, 51.2], "y_range": [-25.6, 25.6], "z_range": [-3.0, 3.0], "voxel_size": [0.4] * 3,
           "frame_id": "lidar"}
    g = GridSpec.from_dict(old)
    assert not g.ground_aligned and g.frame_id == "lidar" and g.z_range == (-3.0, 3.0)
    assert g.height_origin == -3.0  # legacy heights are above the grid floor
    assert "legacy" in g.frame_description
    # keys missing from an old record take the old defaults, not the new base-frame ones
    assert GridSpec.from_dict({"voxel_size": 0.4}) == GridSpec(z_range=(-3.0, 3.0), frame_id="lidar",
                                                                ground_aligned=False)
    # written again, the record says so and loads as the same legacy grid
    assert GridSpec.from_dict(g.to_dict()) == g and g.to_dict()["ground_aligned"] is False


def test_point_to_index_by_hand():
    g = GridSpec()
    # (10.2 - 0) / 0.4 = 25.5 -> 25; (-3.0 + 25.6) / 0.4 = 56.5 -> 56; (0.3 + 0.2) / 0.4 = 1.25 -> 1
    idx = g.point_to_index(np.array([[10.2, -3.0, 0.3]]))
    assert idx.tolist() == [[25, 56, 1]]
    c = g.index_to_center(idx)
    np.testing.assert_allclose(c, [[10.2, -3.0, 0.4]], atol=1e-9)


def test_in_bounds_is_max_exclusive():
    g = GridSpec()
    pts = np.array([[0.0, -25.6, -0.2], [51.2, 0, 0], [51.19, 25.59, 5.79], [-0.01, 0, 0], [1.0, 0, 5.8]])
    assert g.in_bounds(pts).tolist() == [True, False, True, False, False]


def test_voxel_centers_round_trip():
    g = GridSpec(x_range=(0, 2.0), y_range=(-1, 1.0), z_range=(0, 1.2), voxel_size=0.4)
    assert g.shape == (5, 5, 3)
    centers = g.voxel_centers().reshape(-1, 3)
    idx = g.point_to_index(centers)
    expected = np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1).reshape(-1, 3)
    assert (idx == expected).all()


def test_normalize_edges():
    g = GridSpec()
    n = g.normalize(np.array([[0.0, -25.6, -0.2], [51.2, 25.6, 5.8]]))
    np.testing.assert_allclose(n, [[-1, -1, -1], [1, 1, 1]], atol=1e-6)


def test_bad_specs_raise_clear_errors():
    with pytest.raises(RollsError, match="whole number"):
        GridSpec(x_range=(0, 1.0), voxel_size=0.3)
    with pytest.raises(RollsError, match="min < max"):
        GridSpec(z_range=(3, -3))
    with pytest.raises(RollsError, match="unknown keys"):
        GridSpec.from_dict({"voxel": 0.4})
    with pytest.raises(RollsError, match="ground_aligned must be true or false"):
        GridSpec(ground_aligned="yes")
    with pytest.raises(RollsError, match="frame_id must be a non-empty string"):
        GridSpec(frame_id="")


def test_dict_round_trip():
    g = GridSpec(voxel_size=(0.4, 0.4, 0.2), z_range=(-3, 3))
    assert GridSpec.from_dict(g.to_dict()) == g
    assert GridSpec.from_dict(GridSpec().to_dict()) == GridSpec()
