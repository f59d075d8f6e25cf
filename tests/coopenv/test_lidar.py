import numpy as np
import pytest

from coopenv.lidar import PRESETS, LidarSimulator, box_triangles
from perception.utils.geometry import pose_matrix, transform_points


def clean(channels=8, azimuth_steps=360, **kwargs) -> LidarSimulator:
    """A small noise-free simulator."""
    return LidarSimulator(channels, azimuth_steps, range_noise=0.0, **kwargs)


def wall(x: float, width: float = 200.0, height: float = 60.0) -> np.ndarray:
    """A 1 m thick wall whose near face is the plane x = ``x``."""
    return np.array([[x + 0.5, 0.0, 0.0, 1.0, width, height, 0.0]])


def test_wall_at_distance_d_returns_range_d():
    lidar = clean(vertical_fov=(-10.0, 10.0))
    for d in (5.0, 17.5, 60.0):
        scan = lidar.scan_many(lidar.mount(0.0, 0.0, 0.0)[None], wall(d))[0]
        on_wall = scan.points[scan.hit == 0]
        assert len(on_wall) > 0
        np.testing.assert_allclose(on_wall[:, 0], d, atol=2e-3)
        # The ray straight ahead of each channel has range d / cos(elevation), unless the ground comes first.
        ahead = on_wall[np.abs(on_wall[:, 1]) < 1e-6]
        elevation = np.radians(np.linspace(-10, 10, 8))
        elevation = elevation[lidar.mount_height + d * np.tan(elevation) > 0]
        np.testing.assert_allclose(np.sort(np.linalg.norm(ahead[:, :3], axis=1)), np.sort(d / np.cos(elevation)),
                                   rtol=1e-5)


def test_points_are_in_the_sensor_frame():
    lidar = clean()
    pose = pose_matrix(30.0, -12.0, 1.9, yaw=np.pi / 2)      # facing +y: the wall at y = -12 + 8 is ahead
    box = np.array([[30.0, -12.0 + 8.5, 0.0, 200.0, 1.0, 60.0, 0.0]])
    scan = lidar.scan_many(pose[None], box)[0]
    on_wall = scan.points[scan.hit == 0]
    np.testing.assert_allclose(on_wall[:, 0], 8.0, atol=2e-3)
    world = transform_points(scan.points[scan.hit == -1].astype(np.float64), pose)
    np.testing.assert_allclose(world[:, 2], 0.0, atol=2e-3)   # ground returns lie on z = 0


def test_far_from_the_origin_keeps_millimetres():
    lidar = clean()
    scan = lidar.scan_many(lidar.mount(8000.0, -3000.0, 0.0)[None], wall(8000.0 + 12.0))[0]
    np.testing.assert_allclose(scan.points[scan.hit == 0, 0], 12.0, atol=2e-3)


def test_near_box_hides_far_box():
    lidar = clean(16, 720)
    near = [10.0, 0.0, 1.5, 1.0, 6.0, 3.0, 0.0]
    far = [25.0, 0.0, 0.8, 1.0, 2.0, 1.6, 0.0]
    pose = lidar.mount(0.0, 0.0, 0.0)[None]
    alone = lidar.scan_many(pose, np.array([far]))[0].counts(1)
    both = lidar.scan_many(pose, np.array([near, far]))[0].counts(2)
    assert alone[0] > 5
    assert both[0] > 0 and both[1] == 0


def test_counts_match_the_beam_pattern():
    channels, steps, height = 16, 180, 1.9
    lidar = clean(channels, steps, vertical_fov=(-30.0, 10.0), max_range=200.0, mount_height=height)
    pose = lidar.mount(0.0, 0.0, 0.0)[None]
    ground = lidar.scan_many(pose, np.zeros((0, 7)))[0]
    elevation = np.linspace(-30.0, 10.0, channels)
    assert len(ground.points) == np.sum(elevation < 0) * steps
    assert np.all(ground.hit == -1)
    got = np.degrees(np.arctan2(ground.points[:, 2], np.linalg.norm(ground.points[:, :2], axis=1)))
    np.testing.assert_allclose(np.unique(np.round(got, 3)), np.round(elevation[elevation < 0], 3), atol=2e-3)
    azimuth = np.degrees(np.arctan2(ground.points[:, 1], ground.points[:, 0])) % 360
    np.testing.assert_allclose(np.unique(np.round(azimuth, 2)), np.arange(steps) * 360 / steps, atol=0.02)
    # Radius of each ring: height / tan(-elevation).
    radius = np.linalg.norm(ground.points[:, :2], axis=1)
    expected = height / np.tan(-np.radians(np.repeat(elevation[elevation < 0], steps)))
    np.testing.assert_allclose(radius, expected, rtol=1e-4)
    # Inside a closed room every ray returns something: the ground or a wall.
    room = np.array([[0.0, 0.0, 0.0, 40.0, 40.0, 30.0, 0.3]])
    assert len(lidar.scan_many(pose, room)[0].points) == channels * steps
    # A short range loses the far rings.
    short = clean(channels, steps, vertical_fov=(-30.0, 10.0), max_range=5.0, mount_height=height)
    slant = height / np.sin(-np.radians(elevation[elevation < 0]))
    assert len(short.scan(pose[0], np.zeros((0, 7)))) == np.sum(slant <= 5.0) * steps


def test_own_vehicle_is_not_returned():
    lidar = clean(32, 360, vertical_fov=(-25.0, 2.0))
    car = np.array([[0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.4], [12.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    pose = lidar.mount(0.0, 0.0, 0.4)
    with_own = lidar.scan_many(pose[None], car)[0]
    without = lidar.scan_many(pose[None], car, own_boxes=[0])[0]
    assert with_own.counts(2)[0] > 0
    assert without.counts(2)[0] == 0
    # Rays the roof blocks are gone, not passed through to the ground.
    assert len(without.points) == len(with_own.points) - with_own.counts(2)[0]
    assert without.counts(2)[1] == with_own.counts(2)[1]
    np.testing.assert_array_equal(lidar.scan(pose, car, own_box=0), without.points)


def test_labels_agree_with_points():
    lidar = clean(32, 512, vertical_fov=(-25.0, 5.0))
    rng = np.random.default_rng(3)
    boxes = np.zeros((12, 7))
    boxes[:, :2] = rng.uniform(-25, 25, (12, 2))
    boxes[:, 3:6] = rng.uniform([1, 1, 1], [6, 3, 4], (12, 3))
    boxes[:, 2] = boxes[:, 5] / 2
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 12)
    pose = lidar.mount(0.0, 0.0, 0.3)
    scan = lidar.scan_many(pose[None], boxes)[0]
    world = transform_points(scan.points.astype(np.float64), pose)[:, :3]
    on_box = scan.hit >= 0
    box = boxes[scan.hit[on_box]]
    offset = world[on_box] - box[:, :3]
    cos, sin = np.cos(box[:, 6]), np.sin(box[:, 6])
    local = np.stack([cos * offset[:, 0] + sin * offset[:, 1], -sin * offset[:, 0] + cos * offset[:, 1],
                      offset[:, 2]], axis=1)
    half = box[:, 3:6] / 2
    assert np.all(np.abs(local) <= half + 2e-3)                               # inside the box it names
    assert np.all(np.min(half - np.abs(local), axis=1) <= 2e-3)               # and on its surface
    np.testing.assert_allclose(world[~on_box, 2], 0.0, atol=2e-3)
    np.testing.assert_array_equal(scan.counts(12), np.bincount(scan.hit[on_box], minlength=12))


def test_intensity_model():
    lidar = clean(1, 4, vertical_fov=(0.0, 0.0), mount_height=1.0)
    pose = lidar.mount(0.0, 0.0, 0.0)[None]
    near = lidar.scan_many(pose, wall(10.0), reflectivity=[0.8])[0].points
    far = lidar.scan_many(pose, wall(50.0), reflectivity=[0.8])[0].points
    assert len(near) == len(far) == 1   # only the ray straight ahead reaches the wall
    np.testing.assert_allclose(near[0, 3], 0.8 * np.exp(-0.004 * 10), rtol=1e-5)
    np.testing.assert_allclose(far[0, 3], 0.8 * np.exp(-0.004 * 50), rtol=1e-5)
    # A grazing hit is dimmer than a head-on one.
    slanted = lidar.scan_many(pose, np.array([[10.5, 0.0, 0.0, 1.0, 200.0, 60.0, np.radians(60)]]))[0].points
    assert slanted[0, 3] < near[0, 3] * 0.6
    points = LidarSimulator(16, 180).scan(pose[0], wall(8.0))
    assert np.all((points[:, 3] >= 0) & (points[:, 3] <= 1))


def test_range_noise_and_dropout():
    pose = pose_matrix(0.0, 0.0, 1.9)[None]
    exact = clean(16, 720, vertical_fov=(-5.0, 5.0)).scan_many(pose, wall(20.0))[0]
    noisy = LidarSimulator(16, 720, vertical_fov=(-5.0, 5.0), range_noise=0.05, seed=1).scan_many(pose, wall(20.0))[0]
    np.testing.assert_array_equal(noisy.hit, exact.hit)
    on_wall = exact.hit == 0
    error = np.linalg.norm(noisy.points[on_wall, :3], axis=1) - np.linalg.norm(exact.points[on_wall, :3], axis=1)
    assert abs(error.mean()) < 0.01 and 0.04 < error.std() < 0.06
    # The noise moves points along their rays.
    unit = exact.points[on_wall, :3] / np.linalg.norm(exact.points[on_wall, :3], axis=1, keepdims=True)
    np.testing.assert_allclose(noisy.points[on_wall, :3], unit * (error + 20.0 / unit[:, 0])[:, None], atol=1e-3)
    pose = pose[0]
    # Drop-out removes that share of rays, reproducibly for a seed.
    full = clean(16, 720).scan(pose, wall(20.0))
    dropped = clean(16, 720, dropout=0.3, seed=5)
    first = dropped.scan(pose, wall(20.0), rng=np.random.default_rng(9))
    again = dropped.scan(pose, wall(20.0), rng=np.random.default_rng(9))
    other = dropped.scan(pose, wall(20.0), rng=np.random.default_rng(10))
    assert abs(len(first) / len(full) - 0.7) < 0.02
    np.testing.assert_array_equal(first, again)
    assert len(other) != len(first) or not np.array_equal(other, first)


def test_seeded_simulators_repeat():
    boxes = np.array([[8.0, 2.0, 0.8, 4.5, 1.9, 1.6, 0.3]])
    pose = pose_matrix(0.0, 0.0, 1.9)
    a = LidarSimulator(16, 360, dropout=0.2, seed=4)
    b = LidarSimulator(16, 360, dropout=0.2, seed=4)
    for _ in range(3):
        np.testing.assert_array_equal(a.scan(pose, boxes), b.scan(pose, boxes))
    assert not np.array_equal(a.scan(pose, boxes), LidarSimulator(16, 360, dropout=0.2, seed=5).scan(pose, boxes))


def test_batched_scan_equals_separate_scans():
    lidar = clean(16, 256)
    boxes = np.array([[8.0, 2.0, 0.8, 4.5, 1.9, 1.6, 0.3], [-6.0, -4.0, 0.8, 4.5, 1.9, 1.6, 1.0],
                      [20.0, 10.0, 5.0, 10.0, 10.0, 10.0, 0.0]])
    poses = lidar.mount(np.array([8.0, -6.0, 0.0]), np.array([2.0, -4.0, 0.0]), np.array([0.3, 1.0, 2.0]))
    scans = lidar.scan_many(poses, boxes, own_boxes=[0, 1, None])
    assert len(scans) == 3
    for pose, own, scan in zip(poses, [0, 1, None], scans, strict=True):
        single = lidar.scan_many(pose[None], boxes, own_boxes=[own])[0]
        np.testing.assert_array_equal(scan.points, single.points)
        np.testing.assert_array_equal(scan.hit, single.hit)
    assert lidar.scan_many(np.zeros((0, 4, 4)), boxes) == []


def test_presets():
    for name, spec in PRESETS.items():
        lidar = LidarSimulator.preset(name)
        assert lidar.rays == spec["channels"] * spec["azimuth_steps"]
        assert lidar.vertical_fov == spec["vertical_fov"]
    assert LidarSimulator.preset("32").vertical_fov == (-25.0, 2.0)          # OPV2V's CARLA sensor
    assert LidarSimulator.preset("64", max_range=80.0).max_range == 80.0
    with pytest.raises(ValueError, match="name"):
        LidarSimulator.preset("128")


def test_box_triangles_face_outward():
    triangles = box_triangles(np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.7]]))
    assert triangles.shape == (12, 3, 3)
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, triangles.mean(axis=1) - [1.0, 2.0, 3.0]) > 0)


@pytest.mark.parametrize("kwargs, name", [
    (dict(channels=0), "channels"),
    (dict(channels=2.5), "channels"),
    (dict(azimuth_steps=-1), "azimuth_steps"),
    (dict(vertical_fov=(5.0, -5.0)), "vertical_fov"),
    (dict(vertical_fov=(0.0, 0.0)), "vertical_fov"),
    (dict(vertical_fov="wide"), "vertical_fov"),
    (dict(max_range=0.0), "max_range"),
    (dict(max_range=float("inf")), "max_range"),
    (dict(mount_height=-1.0), "mount_height"),
    (dict(range_noise=-0.1), "range_noise"),
    (dict(dropout=1.0), "dropout"),
    (dict(dropout=-0.2), "dropout"),
    (dict(box_reflectivity=1.5), "box_reflectivity"),
    (dict(attenuation="x"), "attenuation"),
])
def test_bad_arguments_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        LidarSimulator(**{"channels": 4, "azimuth_steps": 8, **kwargs})


@pytest.mark.parametrize("call, name", [
    (lambda lidar: lidar.scan(np.eye(3), np.zeros((0, 7))), "sensor_pose"),
    (lambda lidar: lidar.scan(np.full((4, 4), np.nan), np.zeros((0, 7))), "sensor_pose"),
    (lambda lidar: lidar.scan(np.eye(4), np.zeros((2, 6))), "boxes"),
    (lambda lidar: lidar.scan(np.eye(4), np.full((1, 7), np.inf)), "boxes"),
    (lambda lidar: lidar.scan(np.eye(4), -np.ones((1, 7))), "boxes"),
    (lambda lidar: lidar.scan(np.eye(4), np.zeros((1, 7)), own_box=3), "own_boxes"),
    (lambda lidar: lidar.scan_many(np.eye(4), np.zeros((1, 7))), "sensor_poses"),
    (lambda lidar: lidar.scan_many(np.eye(4)[None], np.zeros((1, 7)), own_boxes=[0, 0]), "own_boxes"),
    (lambda lidar: lidar.scan_many(np.eye(4)[None], np.zeros((1, 7)), reflectivity=[0.5, 0.5]), "reflectivity"),
    (lambda lidar: lidar.scan_many(np.eye(4)[None], np.zeros((1, 7)), reflectivity=[2.0]), "reflectivity"),
    (lambda lidar: lidar.scan(np.eye(4), np.zeros((0, 7)), rng=3), "rng"),
    (lambda lidar: lidar.scan(pose_matrix(0, 0, 1.0), np.array([[0, 0, 1.0, 4, 2, 3, 0]]), own_box=0), "inside"),
])
def test_bad_scan_inputs_are_named(call, name):
    with pytest.raises(ValueError, match=name):
        call(LidarSimulator(4, 8))


def test_settling_near_ground_rays_changes_nothing(monkeypatch):
    """Rays that end on the ground before any box are settled without Embree; tracing every ray must give the
    same sweep, own boxes (level and tilted sensors) included."""
    rng = np.random.default_rng(8)
    boxes = np.zeros((25, 7))
    boxes[:, :2] = rng.uniform(-30, 30, (25, 2))
    boxes[:, 3:6] = rng.uniform([1, 1, 1], [6, 3, 3], (25, 3))
    boxes[:, 2] = boxes[:, 5] / 2
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 25)
    boxes[:3, :7] = [[0, 0, 0.75, 4.5, 1.9, 1.5, 0.3], [5, 5, 0.75, 4.5, 1.9, 1.5, -1.0], [-9, 3, 0.75, 5, 2, 1.5, 2]]
    lidar = clean(32, 512, vertical_fov=(-30.0, 5.0), dropout=0.2)
    poses = np.stack([pose_matrix(0, 0, 1.9, yaw=0.3), pose_matrix(5, 5, 1.9, yaw=-1.0),
                      pose_matrix(-9, 3, 1.9, pitch=0.05, yaw=2.0), pose_matrix(20, -20, 1.0)])
    own = [0, 1, 2, None]
    fast = lidar.scan_many(poses, boxes, own_boxes=own, rng=np.random.default_rng(1))
    monkeypatch.setattr(LidarSimulator, "_rays_to_trace",
                        lambda self, poses, boxes, own, limit: (np.arange(len(limit)), np.zeros(0, np.int64)))
    slow = lidar.scan_many(poses, boxes, own_boxes=own, rng=np.random.default_rng(1))
    assert sum(len(s.points) for s in slow) > 10000
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a.hit, b.hit)
        np.testing.assert_allclose(a.points, b.points, atol=1e-5)


def test_frames_are_assembled_from_boxes_statics_and_a_lidar():
    from coopenv.sources.frame_assembly import Carrier, assemble_frame

    lidar = LidarSimulator(16, 512, range_noise=0.0)
    boxes = np.array([[0, 0, 0.75, 5, 2, 1.5, 0], [15, 0, 0.75, 5, 2, 1.5, 0], [30, 0, 0.75, 5, 2, 1.5, 0],
                      [0, 10, 0.85, 0.6, 0.6, 1.7, 0]])
    classes, ids = np.array([0, 0, 0, 1]), np.array([7, 8, 9, 1_000_000])
    wall = np.array([[22.0, 0.0, 2.0, 0.4, 20.0, 4.0, 0.0]])       # hides the third car from both CAVs
    carriers = [Carrier("a", 0, 3.0), Carrier("b", 1, 0.0)]
    frame = assemble_frame(0.5, boxes, classes, ids, carriers, wall, [0.35], lidar, np.random.default_rng(0))
    assert frame.timestamp == 0.5 and list(frame.cavs) == ["a", "b"]
    assert frame.cavs["a"].object_id == 7 and frame.cavs["a"].speed == 3.0 and frame.cavs["b"].object_id == 8
    np.testing.assert_allclose(frame.cavs["b"].pose[:3, 3], [15, 0, lidar.mount_height])
    num_points = frame.objects.num_points
    assert num_points.shape == (4, 2) and num_points[0, 0] == 0 and num_points[1, 1] == 0    # not itself
    assert num_points[1, 0] > 0 and num_points[0, 1] > 0 and num_points[3, 0] > 0
    assert num_points[2].sum() == 0                                                       # behind the wall
    np.testing.assert_array_equal(frame.objects.ids, ids)
    for bad, name in ((dict(boxes=boxes[:, :6]), "boxes"), (dict(classes=classes[:3]), "classes"),
                      (dict(carriers=[Carrier("a", 4, 0.0)]), "rows"), (dict(static_reflectivity=[]), "static")):
        arguments = dict(timestamp=0.5, boxes=boxes, classes=classes, ids=ids, carriers=carriers, static_boxes=wall,
                         static_reflectivity=[0.35], lidar=lidar, rng=np.random.default_rng(0)) | bad
        with pytest.raises(ValueError, match=name):
            assemble_frame(**arguments)
