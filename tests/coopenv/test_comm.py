import numpy as np
import pytest

from coopenv.comm import BOXES, FULL, SPARSE, PayloadSizes, allocate, budget_bytes


def test_link_presets_are_rate_over_ten_frames():
    assert budget_bytes("dsrc-27") == 337_500
    assert budget_bytes("cv2x-7.2") == 90_000
    assert budget_bytes("dsrc-3.6") == 45_000
    assert budget_bytes(12345) == 12345
    for bad in ("5g", 0, -3, float("nan"), True):
        with pytest.raises(ValueError, match="budget"):
            budget_bytes(bad)


def test_payload_bytes_by_hand():
    sizes = PayloadSizes(cells=6400, values_per_cell=16, bytes_per_value=2, sparse_fraction=0.1)
    cost = sizes.cost([0, 10])
    assert cost[:, 0].tolist() == [0, 0]
    assert cost[1, BOXES] == 32 + 10 * 33
    assert cost[1, SPARSE] == 32 + 640 * 16 * 2 + 800  # 640 uint32 indices (2,560 B) > a 800-byte bitmap
    assert cost[1, FULL] == 32 + 6400 * 16 * 2
    assert sizes.handshake(10) == 48 + 40
    tiny = PayloadSizes(cells=6400, values_per_cell=16, sparse_fraction=0.01)
    assert tiny.cost(0)[SPARSE] == 32 + 64 * 16 * 2 + 64 * 4  # a short index list beats the bitmap


def test_allocation_per_receiver_serves_cheapest_first():
    receivers = np.array([0, 0, 0, 1, 1])
    costs = np.array([500, 100, 300, 700, 50])
    allocation = allocate(receivers, costs, handshake=np.array([100, 100]), budget=550)
    assert allocation.served.tolist() == [False, True, True, False, True]
    assert allocation.bytes.tolist() == [500, 150] and allocation.dropped.tolist() == [1, 1]


def test_allocation_on_a_shared_channel():
    receivers = np.array([0, 1, 1, 2])
    costs = np.array([400, 100, 300, 200])
    allocation = allocate(receivers, costs, handshake=np.array([50, 50, 0]), budget=700, shared_channel=True)
    assert allocation.served.tolist() == [False, True, True, True]  # 100 + 200 + 300 fit in 700 - 100
    assert allocation.bytes.sum() <= 700 and allocation.dropped.tolist() == [1, 0, 0]


def test_no_requests():
    allocation = allocate(np.zeros(0, np.int64), np.zeros(0, np.int64), np.array([10, 20]), 100)
    assert allocation.bytes.tolist() == [10, 20] and allocation.dropped.tolist() == [0, 0]
