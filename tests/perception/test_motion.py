import numpy as np
import torch

from perception.models.motion import move_object_cells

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
