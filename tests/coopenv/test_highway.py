import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from coopenv.lidar import LidarSimulator
from coopenv.sources import FrameSource
from coopenv.sources.highway import PEDESTRIAN_SIZE, SCENARIOS, HighwaySource
from perception.datasets.scene import PEDESTRIAN, VEHICLE
from perception.utils.boxes import bev_iou
from perception.utils.geometry import transform_points


def small_lidar(**kwargs) -> LidarSimulator:
    return LidarSimulator(16, 256, **kwargs)


@pytest.fixture(scope="module")
def intersection_run():
    """Frames 0..150 of one intersection episode with a small noise-free LiDAR, at highway-env's own traffic
    (pedestrians cross when it is clear)."""
    source = HighwaySource("intersection", n_cavs=4, seed=3, lidar=small_lidar(range_noise=0.0), episode_frames=151,
                           env_config={"initial_vehicle_count": 10, "spawn_probability": 0.6})
    frames = [source.reset()] + [source.step() for _ in range(150)]
    return source, frames


def assert_frames_equal(a, b):
    assert a.timestamp == b.timestamp and list(a.cavs) == list(b.cavs)
    np.testing.assert_array_equal(a.objects.boxes, b.objects.boxes)
    np.testing.assert_array_equal(a.objects.ids, b.objects.ids)
    np.testing.assert_array_equal(a.objects.num_points, b.objects.num_points)
    for cav_id in a.cavs:
        np.testing.assert_array_equal(a.cavs[cav_id].pose, b.cavs[cav_id].pose)
        np.testing.assert_array_equal(a.cavs[cav_id].points, b.cavs[cav_id].points)


def test_deterministic_for_a_seed_over_several_steps():
    runs = []
    for _ in range(2):
        source = HighwaySource("intersection", n_cavs=3, seed=11, lidar=small_lidar(dropout=0.1))
        runs.append([source.reset()] + [source.step() for _ in range(15)])
    for a, b in zip(*runs, strict=True):
        assert_frames_equal(a, b)
    other = HighwaySource("intersection", n_cavs=3, seed=12, lidar=small_lidar())
    assert not np.array_equal(other.reset().objects.boxes[:3], runs[0][0].objects.boxes[:3])
    # reset(seed) restarts that seed's first episode; reset() moves on to the next episode.
    source = HighwaySource("intersection", n_cavs=3, seed=0, lidar=small_lidar(dropout=0.1))
    source.reset()
    assert_frames_equal(source.reset(11), runs[0][0])
    assert not np.array_equal(source.reset().objects.boxes[:3], runs[0][0].objects.boxes[:3])


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_each_scenario_builds_and_steps(scenario):
    source = HighwaySource(scenario, n_cavs=2, seed=0, lidar=small_lidar(), episode_frames=5)
    assert isinstance(source, FrameSource)
    frames = [source.reset()] + [source.step() for _ in range(4)]
    assert source.remaining == 0
    with pytest.raises(RuntimeError, match="ended"):
        source.step()
    np.testing.assert_allclose([f.timestamp for f in frames], [0.0, 0.1, 0.2, 0.3, 0.4])
    for frame in frames:
        assert list(frame.cavs) == ["cav0", "cav1"]
        for cav in frame.cavs.values():
            assert len(cav.points) > 100 and cav.object_id in frame.objects.ids
            own = frame.objects.boxes[frame.objects.ids == cav.object_id][0]
            np.testing.assert_allclose(cav.pose[:2, 3], own[:2])
            assert cav.pose[2, 3] == pytest.approx(1.9)
        assert frame.objects.visible.sum() >= 2
    moved = np.linalg.norm(frames[-1].cavs["cav0"].pose[:2, 3] - frames[0].cavs["cav0"].pose[:2, 3])
    assert moved > 0.5
    assert len(source.static_boxes) > 0


def test_boxes_have_class_sizes(intersection_run):
    _, frames = intersection_run
    objects = frames[-1].objects
    vehicles, pedestrians = objects.boxes[objects.classes == VEHICLE], objects.boxes[objects.classes == PEDESTRIAN]
    np.testing.assert_allclose(vehicles[:, 3:6], np.tile([5.0, 2.0, 1.5], (len(vehicles), 1)))
    np.testing.assert_allclose(pedestrians[:, 3:6], np.tile(PEDESTRIAN_SIZE, (len(pedestrians), 1)))
    np.testing.assert_allclose(objects.boxes[:, 2], objects.boxes[:, 5] / 2)


def test_traffic_drives_on_the_right(intersection_run):
    _, frames = intersection_run
    checked = 0
    for frame in frames:
        boxes = frame.objects.boxes[frame.objects.classes == VEHICLE]
        x, y, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 6]
        on_access_road = (((np.abs(y) > 15) & (np.abs(x) < 5)) | ((np.abs(x) > 15) & (np.abs(y) < 5))) & (
            np.maximum(np.abs(x), np.abs(y)) < 80)
        # The road's axis is on each vehicle's left: cross(heading, axis - position) > 0.
        left = x * np.sin(yaw) - y * np.cos(yaw)
        assert np.all(left[on_access_road] > 0)
        checked += on_access_road.sum()
    assert checked > 50


def test_cavs_persist_and_ids_are_stable(intersection_run):
    _, frames = intersection_run
    assert all(list(f.cavs) == ["cav0", "cav1", "cav2", "cav3"] for f in frames)
    own_ids = [[cav.object_id for cav in f.cavs.values()] for f in frames]
    assert all(ids == own_ids[0] for ids in own_ids)
    # An object keeps its id: its centre moves little from one frame to the next.
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        common, ia, ib = np.intersect1d(a.objects.ids, b.objects.ids, return_indices=True)
        assert len(common) >= len(a.objects) - 2
        assert np.all(np.linalg.norm(a.objects.boxes[ia, :2] - b.objects.boxes[ib, :2], axis=1) < 2.5)


def test_num_points_agree_with_the_points(intersection_run):
    _, frames = intersection_run
    mismatch, total = 0, 0
    for frame in frames[::10]:
        boxes = frame.objects.boxes
        for column, cav in enumerate(frame.cavs.values()):
            world = transform_points(cav.points.astype(np.float64), cav.pose)[:, :3]
            offset = world[None] - boxes[:, None, :3]
            cos, sin = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
            along = cos * offset[..., 0] + sin * offset[..., 1]
            across = -sin * offset[..., 0] + cos * offset[..., 1]
            inside = ((np.abs(along) <= boxes[:, 3:4] / 2 + 0.02) & (np.abs(across) <= boxes[:, 4:5] / 2 + 0.02)
                      & (np.abs(offset[..., 2]) <= boxes[:, 5:6] / 2 + 0.02))
            counted = inside.sum(axis=1)
            mismatch += np.abs(counted - frame.objects.num_points[:, column]).sum()
            total += frame.objects.num_points[:, column].sum()
            assert frame.objects.num_points[frame.objects.ids == cav.object_id, column] == 0   # not itself
    assert total > 500 and mismatch <= 0.01 * total


def test_pedestrians_walk_sidewalks_and_cross_when_clear(intersection_run):
    source, frames = intersection_run
    crossing = 0
    for frame in frames:
        objects = frame.objects
        people = objects.boxes[objects.classes == PEDESTRIAN]
        assert len(people) == source.n_pedestrians == 12
        x, y = np.abs(people[:, 0]), np.abs(people[:, 1])
        # On a sidewalk (6.5 m off an axis), a corner, or a crosswalk (13.5 m out).
        on_network = ((np.abs(np.minimum(x, y) - 6.5) < 1.01) | (np.abs(np.minimum(x, y) - 7.5) < 1.01)
                      | (np.abs(np.maximum(x, y) - 13.5) < 0.01))
        assert np.all(on_network)
        on_road = np.minimum(x, y) < 4.0
        crossing += on_road.sum()
        vehicles = objects.boxes[objects.classes == VEHICLE]
        assert not np.any(bev_iou(people, vehicles) > 0)
    assert crossing > 0
    steps = np.linalg.norm(frames[1].objects.boxes[frames[1].objects.classes == PEDESTRIAN, :2]
                           - frames[0].objects.boxes[frames[0].objects.classes == PEDESTRIAN, :2], axis=1)
    assert np.all(steps <= 0.17) and np.sum(steps > 0.1) >= 6    # 1.1-1.6 m/s at 10 Hz, most walking


def test_occluders_exist_and_hide_objects(intersection_run):
    source, frames = intersection_run
    statics = source.static_boxes
    buildings = statics[statics[:, 5] >= 8.0]
    quadrants = {(np.sign(x), np.sign(y)) for x, y in buildings[:, :2]}
    assert quadrants == {(-1, -1), (-1, 1), (1, -1), (1, 1)}
    hidden = 0
    for frame in frames[::10]:
        for column, cav in enumerate(frame.cavs.values()):
            distance = np.linalg.norm(frame.objects.boxes[:, :2] - cav.pose[:2, 3], axis=1)
            hidden += np.sum((distance < 40) & (distance > 3) & (frame.objects.num_points[:, column] == 0))
    assert hidden > 0
    assert len(frames[-1].objects) == len(source.env.road.vehicles) + source.n_pedestrians   # statics are no objects


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_static_boxes_keep_off_the_lanes(scenario):
    source = HighwaySource(scenario, n_cavs=1, seed=0, lidar=small_lidar())
    source.reset()
    lanes = [lane for ends in source.env.road.network.graph.values() for group in ends.values() for lane in group]
    points, half_width = [], []
    for lane in lanes:
        length = min(lane.length, 2000.0)
        s = np.arange(0.0, length, 1.0)
        xy = np.array([lane.position(value, 0.0) for value in s])
        points.append(np.c_[xy[:, 0], -xy[:, 1]])
        half_width.append(np.full(len(s), lane.width_at(0.0) / 2))
    points, half_width = np.vstack(points), np.concatenate(half_width)
    statics = source.static_boxes[source.static_boxes[:, 0] < 2100.0]
    if scenario == "merge":
        statics = statics[:-1]   # highway-env's own barrier at the end of the merging lane stands on it
    offset = points[None] - statics[:, None, :2]
    cos, sin = np.cos(statics[:, 6])[:, None], np.sin(statics[:, 6])[:, None]
    along = np.abs(cos * offset[..., 0] + sin * offset[..., 1]) - statics[:, 3:4] / 2
    across = np.abs(-sin * offset[..., 0] + cos * offset[..., 1]) - statics[:, 4:5] / 2
    gap = np.hypot(np.maximum(along, 0), np.maximum(across, 0))
    assert np.all(gap >= half_width[None] - 1e-6)


def test_scenarios_do_not_leak_driver_settings():
    before = {name: getattr(IDMVehicle, name) for name in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}
    HighwaySource("intersection", n_cavs=1, lidar=small_lidar()).reset()
    highway = HighwaySource("highway", n_cavs=1, lidar=small_lidar())
    highway.reset()
    assert {name: getattr(IDMVehicle, name) for name in before} == before
    drivers = {type(v) for v in highway.env.road.vehicles}
    assert all(cls.DISTANCE_WANTED == before["DISTANCE_WANTED"] for cls in drivers)
    intersection_driver = type(HighwaySource("intersection", n_cavs=1, lidar=small_lidar()).env.road.vehicles[0])
    assert intersection_driver.DISTANCE_WANTED == 7 and intersection_driver is not IDMVehicle


def test_each_scenario_drives_its_own_driver_importable_by_path():
    from highway_env.utils import class_from_path

    from coopenv.sources.drivers import class_path

    drivers = [spec.driver for spec in SCENARIOS.values()]
    assert len(set(drivers)) == len(drivers)
    for driver in drivers:
        assert issubclass(driver, IDMVehicle) and class_from_path(class_path(driver)) is driver


@pytest.mark.parametrize("kwargs, name", [
    (dict(scenario="parking"), "scenario"),
    (dict(n_cavs=0), "n_cavs"),
    (dict(scenario="roundabout", n_cavs=9), "n_cavs"),
    (dict(frame_rate=0), "frame_rate"),
    (dict(frame_rate=2.5), "frame_rate"),
    (dict(scenario="highway", n_pedestrians=3), "n_pedestrians"),
    (dict(n_pedestrians=-1), "n_pedestrians"),
    (dict(lidar="32"), "lidar"),
    (dict(episode_frames=0), "episode_frames"),
    (dict(substeps=0), "substeps"),
    (dict(env_config=[1, 2]), "env_config"),
])
def test_bad_arguments_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        HighwaySource(**{"lidar": small_lidar(), **kwargs}).reset()


def test_step_before_reset_is_refused():
    with pytest.raises(RuntimeError, match="reset"):
        HighwaySource(lidar=small_lidar()).step()


def test_traffic_is_redrawn_until_there_are_enough_vehicles():
    # Seed 4 starts intersection-v0 at highway-env's own traffic with three vehicles; the source redraws it for
    # four CAVs.
    sparse = {"initial_vehicle_count": 10, "spawn_probability": 0.6}
    frame = HighwaySource("intersection", n_cavs=4, seed=4, lidar=LidarSimulator(4, 64), env_config=sparse).reset()
    assert len(frame.cavs) == 4
    with pytest.raises(ValueError, match="n_cavs=12 but scenario 'roundabout' started with at most"):
        HighwaySource("roundabout", n_cavs=12, seed=0, lidar=LidarSimulator(4, 64)).reset()


def test_the_intersections_default_traffic_is_denser_than_highway_envs_and_env_config_overrides_it():
    source = HighwaySource("intersection", n_cavs=2, seed=0, lidar=LidarSimulator(4, 64))
    assert source.env.config["initial_vehicle_count"] == 20 and source.env.config["spawn_probability"] == 0.9
    source = HighwaySource("intersection", n_cavs=2, seed=0, lidar=LidarSimulator(4, 64),
                           env_config={"initial_vehicle_count": 10})
    assert source.env.config["initial_vehicle_count"] == 10 and source.env.config["spawn_probability"] == 0.9
