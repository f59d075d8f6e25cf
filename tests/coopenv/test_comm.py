import numpy as np
import pytest

from coopenv.comm import BOXES, MessageLevels, PayloadSizes, allocate, budget_bytes


def test_link_presets_are_rate_over_ten_frames():
    assert budget_bytes("dsrc-27") == 337_500
    assert budget_bytes("cv2x-7.2") == 90_000
    assert budget_bytes("dsrc-3.6") == 45_000
    assert budget_bytes(12345) == 12345
    for bad in ("5g", 0, 0.5, -3, float("nan"), True):
        with pytest.raises(ValueError, match="budget"):
            budget_bytes(bad)


def test_payload_bytes_by_hand():
    sizes = PayloadSizes(cells=6400, values_per_cell=16, bytes_per_value=2)
    levels = MessageLevels((0.01, 0.1))
    cost = levels.cost(sizes, [0, 10])
    assert cost.shape == (2, 5) and cost[:, 0].tolist() == [0, 0]
    request_map = 32 + 400 // 8  # one bit per 4 x 4 cells, with a header
    assert cost[1, BOXES] == 32 + 10 * 37  # box, score, class and velocity per box
    assert cost[1, 2] == 32 + 64 * 16 * 2 + 64 * 4 + request_map  # a short index list beats the bitmap
    assert cost[1, 3] == 32 + 640 * 16 * 2 + 800 + request_map  # 640 uint32 indices (2,560 B) > an 800-byte bitmap
    assert cost[1, levels.full] == 32 + 6400 * 16 * 2
    assert sizes.handshake(10) == 48 + 40


def test_the_default_levels_reach_down_to_boxes_size():
    levels = MessageLevels()
    assert levels.count == 6 and levels.full == 5
    assert levels.names == ["nothing", "boxes", "sparse-0.5%", "sparse-2%", "sparse-10%", "full"]
    assert [levels.kind(k) for k in range(6)] == ["nothing", "boxes", "sparse", "sparse", "sparse", "full"]
    cost = levels.cost(PayloadSizes(cells=6400, values_per_cell=16), 20)
    assert cost[2] <= 5_000 and list(cost[1:]) == sorted(cost[1:])
    for bad in ((0.2, 0.1), (0.0,), (1.5,), "many", (0.1, 0.1), (0.01, 0.02, 0.03, 0.04, 0.05, 0.06)):
        with pytest.raises(ValueError, match="levels"):
            MessageLevels(bad)


def test_allocation_per_receiver_serves_cheapest_first():
    receivers = np.array([0, 0, 0, 1, 1])
    costs = np.array([500, 100, 300, 700, 50])
    allocation = allocate(receivers, costs, handshake=np.array([100, 100]), budget=550)
    assert allocation.served.tolist() == [False, True, True, False, True]
    assert allocation.bytes.tolist() == [500, 150] and allocation.dropped.tolist() == [1, 1]


def test_no_requests():
    allocation = allocate(np.zeros(0, np.int64), np.zeros(0, np.int64), np.array([10, 20]), 100)
    assert allocation.bytes.tolist() == [10, 20] and allocation.dropped.tolist() == [0, 0]


def test_budgets_and_levels_are_bounded_numbers_not_strings():
    from coopenv.comm import MAX_BUDGET, Link

    assert MAX_BUDGET == 10 ** 9 and budget_bytes(MAX_BUDGET) == MAX_BUDGET and budget_bytes(np.float64(5e4)) == 50_000
    for bad in (2 ** 70, 1e300, MAX_BUDGET + 1, float("inf"), np.int64(2 ** 62), "90000", None):
        with pytest.raises(ValueError, match="budget must be a byte count"):
            Link.of(bad)
    assert MessageLevels(np.array([0.01, 0.1])).sparse == (0.01, 0.1)
    for bad in (("0.1", "0.2"), (True,), "0.5", (0.1, None)):
        with pytest.raises(ValueError, match="levels"):
            MessageLevels(bad)
