import numpy as np
import pytest
import torch

from perception.models.motion import FLOW_HORIZON, extrapolate_features, flow_steps, move_object_cells

EXTENT = (-4.0, -4.0, 4.0, 4.0)  # 10 x 10 cells of 0.8 m


def test_an_objects_cells_move_with_it_and_the_cells_it_left_are_emptied():
    features = torch.zeros(2, 10, 10)
    features[:, 4:6, 4:6] = torch.tensor([1.0, 2.0])[:, None, None]  # a car at the centre
    features[:, 0, 0] = 5.0  # the static scene
    box = np.array([[0.0, 0.0, 0.0, 1.6, 1.6, 1.5, 0.0]])
    moved = move_object_cells(features, box, np.array([[1.6, 0.8]]), EXTENT, margin=0.0)
    expected = torch.zeros(2, 10, 10)
    expected[:, 5:7, 6:8] = torch.tensor([1.0, 2.0])[:, None, None]  # two cells along x, one along y
    expected[:, 0, 0] = 5.0
    torch.testing.assert_close(moved, expected)
    torch.testing.assert_close(features[:, 4:6, 4:6].sum(), torch.tensor(12.0))  # the input is left as it was


def test_a_still_object_leaves_the_map_as_it_is():
    features = torch.rand(3, 10, 10)
    box = np.array([[0.0, 0.0, 0.0, 1.6, 1.6, 1.5, 0.3]])
    assert move_object_cells(features, box, np.zeros((1, 2)), EXTENT) is features
    assert move_object_cells(features, np.zeros((0, 7)), np.zeros((0, 2)), EXTENT) is features


def test_a_sub_cell_move_interpolates_between_the_cells_it_straddles():
    features = torch.zeros(1, 10, 10)
    features[0, 4:6, 4:6] = 1.0
    box = np.array([[0.0, 0.0, 0.0, 1.6, 1.6, 1.5, 0.0]])
    moved = move_object_cells(features, box, np.array([[0.4, 0.0]]), EXTENT, margin=0.4)
    # Half a cell along x: the cells of the moved box read halfway between the car's cells and their neighbours.
    np.testing.assert_allclose(moved[0, 4, 3:8].numpy(), [0.0, 0.5, 1.0, 0.5, 0.0], atol=1e-6)


def test_feature_flow_extrapolates_the_change_since_the_previous_map_by_the_steps_asked():
    before, now = torch.zeros(1, 10, 10), torch.zeros(1, 10, 10)
    before[0, 5, 3], now[0, 5, 4] = 1.0, 1.0  # evidence that moved one cell along x in one frame
    now[0, 0, 0] = before[0, 0, 0] = 3.0  # the static scene
    out = extrapolate_features(now, before, np.eye(4), 2.0, EXTENT)
    expected = now.clone()
    expected[0, 5, 4] = 3.0  # 1 + 2 x (1 - 0): the new evidence grows
    expected[0, 5, 3] = 0.0  # 0 + 2 x (0 - 1), floored at the map's smallest value: never below it
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(extrapolate_features(now, before, np.eye(4), 0.0, EXTENT), now)


def test_feature_flow_takes_out_the_senders_own_motion_before_differencing():
    """A static scene seen from a sender that drove 1.6 m (two cells) forward has no flow: the previous map,
    moved into the current frame, is the current map where both see."""
    scene = torch.rand(1, 10, 14)
    before, now = scene[:, :, :10].clone(), scene[:, :, 2:12].clone()  # the world shifts two cells back
    now_from_before = np.eye(4)
    now_from_before[0, 3] = -1.6
    out = extrapolate_features(now, before, now_from_before, 1.0, EXTENT)
    torch.testing.assert_close(out[:, :, :8], now[:, :, :8])  # where the previous map saw it
    torch.testing.assert_close(out[:, :, 8:], now[:, :, 8:])  # beyond it: no change known, none added
    with pytest.raises(ValueError, match="one shape"):
        extrapolate_features(now, before[:, :5], np.eye(4), 1.0, EXTENT)


def test_a_flow_extrapolates_data_at_most_its_horizon_old():
    assert FLOW_HORIZON == 1.0
    assert flow_steps(50.0, 100.0) == 0.5 and flow_steps(100.0, 100.0) == 1.0
    assert flow_steps(200.0, 100.0) is None  # too old: moved by its objects' velocities instead
    with pytest.raises(ValueError, match="interval_ms"):
        flow_steps(100.0, 0.0)
