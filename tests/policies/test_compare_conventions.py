"""policies.compare's ``conventions``: AP as OpenCOOD scores it, the other measures untouched."""

import numpy as np
import pytest

from coopenv.baselines import make_policy
from coopenv.coop_perception import CoopPerceptionEnv
from perception.datasets.samples import SceneLayout, fixed_group
from perception.evaluation.conventions import OPENCOOD_RANGE, cav_names, corners_inside, opencood_order
from perception.utils.geometry import invert_pose, transform_boxes
from policies.cli import main
from policies.compare import _scored, evaluate, policy_actions, sweep

SCENE = {"detector": "oracle", "max_cycles": 6}


def test_opencood_conventions_change_only_the_ap():
    policy = make_policy("knapsack")
    ours = evaluate(policy, episodes=1, seed=5, **SCENE)
    theirs = evaluate(policy, episodes=1, seed=5, conventions="opencood", **SCENE)
    for field in ("agent_frames", "bytes_per_frame", "mean_reward", "requests", "dropped_share"):
        assert getattr(theirs, field) == getattr(ours, field)
    assert theirs.ap_vehicle_50 != ours.ap_vehicle_50
    with pytest.raises(ValueError, match="conventions must be one of"):
        evaluate(policy, episodes=1, conventions="kitti", **SCENE)
    with pytest.raises(ValueError, match="conventions must be one of"):
        sweep({"knapsack": policy}, budgets=("cv2x-7.2",), episodes=1, conventions="kitti", **SCENE)


def test_one_receiver_a_frame_scores_on_opencoods_ground_truth():
    env = CoopPerceptionEnv(**SCENE)
    observations, _ = env.reset(seed=5)
    policy, owns = make_policy("knapsack"), []
    for _ in range(3):
        scene = env.scene_frame
        observations, *_ = env.step(policy_actions(policy, env, observations))
        pairs = {agent: _scored(agent, info, scene, env) for agent, info in env.details().items()}
        ego = list(scene.cavs)[opencood_order(cav_names(scene))[0]]
        assert [agent for agent, scored in pairs.items() if scored] == [ego]
        (detections, truth), = pairs[ego]
        assert corners_inside(detections["boxes"], OPENCOOD_RANGE, with_z=False).all()
        assert corners_inside(truth["boxes"], OPENCOOD_RANGE).all()
        # the ego's own box is scored exactly when one of its partner slots has points on it
        layout = SceneLayout.from_frame(scene)
        k = list(scene.cavs).index(ego)
        own = np.flatnonzero(layout.ids == layout.cav_object_ids[k])
        slots = fixed_group(layout, 1 + env.partners, env.config.scene.communication_range, k)[1:]
        own_box = transform_boxes(layout.boxes[own], invert_pose(layout.poses[k]))
        seen = bool(len(own)) and bool(layout.num_points[own[0], slots].sum() > 0) \
            and bool(corners_inside(own_box, OPENCOOD_RANGE)[0])
        found = any(np.allclose(box[:2], 0.0, atol=1e-6) for box in truth["boxes"])
        assert found == seen
        owns.append(seen)
    assert any(owns)  # the case OpenCOOD differs in: a partner sees the ego


def test_the_command_takes_the_conventions(capsys):
    assert main(["evaluate", "--policy", "knapsack", "--detector", "oracle", "--episodes", "1", "--frames", "3",
                 "--conventions", "opencood"]) == 0
    assert "knapsack" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["evaluate", "--conventions", "kitti"])
