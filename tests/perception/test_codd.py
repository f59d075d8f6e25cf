import warnings

import h5py
import numpy as np
import pytest

from perception.datasets.codd import CODD
from perception.datasets.common import DatasetError, DatasetWarning
from perception.utils.geometry import transform_points

VEHICLES, PEDESTRIANS, POINTS, FRAMES = 3, 2, 40, 3


def snippet_arrays():
    """CODD arrays in UE4 conventions: vehicle 0 drives 2 m per frame along CARLA +y; vehicle 2 and
    pedestrian 1 were never spawned (zero rows); vehicle 0's cloud holds 3 points, the rest is padding."""
    clouds = np.zeros((FRAMES, VEHICLES, POINTS, 4), np.float16)
    poses = np.zeros((FRAMES, VEHICLES, 6), np.float32)
    vehicles = np.zeros((FRAMES, VEHICLES, 8), np.float32)
    pedestrians = np.zeros((FRAMES, PEDESTRIANS, 8), np.float32)
    for k in range(FRAMES):
        poses[k, 0] = [10, 5 + 2 * k, 2, 0, 90, 0]  # x, y, z, pitch, yaw, roll
        poses[k, 1] = [30, 5, 2, 0, 180, 0]
        vehicles[k, 0] = [10, 5 + 2 * k, 0.8, 90, 0, 4.0, 2.0, 1.6]  # x, y, z, yaw, pitch, length, width, height
        vehicles[k, 1] = [20, 5, 0.8, 30, 0, 4.5, 1.8, 1.5]
        pedestrians[k, 0] = [12, -3, 0.9, 45, 0, 0.6, 0.5, 1.8]
        # 5 m ahead and 2 m right of vehicle 0's LiDAR (facing CARLA +y): CARLA (8, 10 + 2k, 1).
        clouds[k, 0, :3] = [[5, 2, -1, 0.5], [-2, -10, -1.25, 0.25], [-1.5, -10.5, -1.5, 0.75]]
        clouds[k, 1, :1] = [[10, 0, -1, 1]]  # 10 m ahead of vehicle 1 (facing -x): CARLA (20, 5, 1), in vehicle 1
    return {"point_cloud": clouds, "lidar_pose": poses, "vehicle_boundingbox": vehicles,
            "pedestrian_boundingbox": pedestrians}


def write_snippet(path, arrays=None, compression="gzip"):
    arrays = snippet_arrays() if arrays is None else arrays
    with h5py.File(path, "w") as handle:
        for key, value in arrays.items():
            handle.create_dataset(key, data=value, compression=compression)
    return path


def test_known_ue4_coordinates_read_back_right(tmp_path):
    frame = CODD(write_snippet(tmp_path / "m1v3p2s0.hdf5"))[1]
    assert frame.timestamp == pytest.approx(0.2) and list(frame.cavs) == ["0", "1"]  # vehicle 2 never spawned
    ego = frame.cavs["0"]
    assert ego.object_id == 0 and ego.points.shape == (3, 4)  # padding dropped
    np.testing.assert_allclose(transform_points(ego.points, ego.pose)[0, :3], [8, -12, 1], atol=1e-3)
    assert ego.points[0, 3] == pytest.approx(0.5)
    assert ego.speed == pytest.approx(10.0)  # 2 m per frame at 5 fps
    assert frame.cavs["1"].speed == 0.0
    assert frame.objects.ids.tolist() == [0, 1, 3] and frame.objects.classes.tolist() == [0, 0, 1]
    np.testing.assert_allclose(frame.objects.boxes, [[10, -7, 0.8, 4, 2, 1.6, -np.pi / 2],
                                                     [20, -5, 0.8, 4.5, 1.8, 1.5, -np.pi / 6],
                                                     [12, 3, 0.9, 0.6, 0.5, 1.8, -np.pi / 4]], atol=1e-5)
    # Vehicle 0's last two points are on vehicle 1 (CARLA (20, 5, 0.75), (20.5, 5.5, 0.5)); vehicle 1's one
    # point too, and it sees nothing else.
    np.testing.assert_array_equal(frame.objects.num_points, [[0, 0], [2, 1], [0, 0]])


def test_first_frame_speed_looks_ahead_and_a_folder_lists_snippets(tmp_path):
    write_snippet(tmp_path / "b.hdf5")
    arrays = snippet_arrays()
    arrays["pointcloud"] = arrays.pop("point_cloud")  # the README's spelling
    write_snippet(tmp_path / "a.h5", arrays, compression=None)
    (tmp_path / "notes.txt").write_text("not a snippet")
    dataset = CODD(tmp_path)
    assert dataset.snippets == ["a", "b"] and len(dataset) == 2 * FRAMES
    assert dataset[0].cavs["0"].speed == pytest.approx(10.0)
    assert [f.timestamp for f in dataset] == pytest.approx([0, 0.2, 0.4] * 2)
    assert CODD(tmp_path / "a.h5", fps=10).frame("a", 2).timestamp == pytest.approx(0.2)
    with pytest.raises(IndexError):
        dataset.frame("a", FRAMES)


def test_non_finite_points_are_dropped_with_a_warning(tmp_path):
    arrays = snippet_arrays()
    arrays["point_cloud"][0, 0, 1, 0] = np.nan
    arrays["point_cloud"][0, 0, 2, 2] = np.inf
    dataset = CODD(write_snippet(tmp_path / "s.hdf5", arrays))
    with pytest.warns(DatasetWarning, match=r"s.hdf5 \(frame 0\), vehicle 0: dropped 2 of 3"):
        assert dataset[0].cavs["0"].points.shape == (1, 4)


@pytest.mark.parametrize("damage, message", [
    (lambda a: a.pop("lidar_pose"), "missing dataset.*lidar_pose"),
    (lambda a: a.update(vehicle_boundingbox=a["vehicle_boundingbox"][:, :2]), "inconsistent CODD shapes"),
    (lambda a: a.update(point_cloud=a["point_cloud"][..., :3]), "inconsistent CODD shapes"),
])
def test_bad_layouts_are_named(tmp_path, damage, message):
    arrays = snippet_arrays()
    damage(arrays)
    with pytest.raises(DatasetError, match=message) as error:
        CODD(write_snippet(tmp_path / "bad.hdf5", arrays))
    assert "bad.hdf5" in str(error.value)


def test_non_finite_poses_raise(tmp_path):
    arrays = snippet_arrays()
    arrays["lidar_pose"][1, 1, 4] = np.nan
    dataset = CODD(write_snippet(tmp_path / "bad.hdf5", arrays))
    with pytest.raises(DatasetError, match=r"bad.hdf5 \(frame 1\): lidar_pose contains NaN"):
        dataset[1]


def test_missing_corrupt_and_truncated_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.hdf5"):
        CODD(tmp_path / "nothing.hdf5")
    (tmp_path / "garbage.hdf5").write_bytes(b"\x89HDF not really" * 100)
    with pytest.raises(DatasetError, match="garbage.hdf5"):
        CODD(tmp_path / "garbage.hdf5")
    path = write_snippet(tmp_path / "cut.hdf5")
    data = path.read_bytes()
    for keep in (0.5, 0.9):
        path.write_bytes(data[:int(len(data) * keep)])
        with pytest.raises(DatasetError, match="cut.hdf5"):
            CODD(path)[FRAMES - 1]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no CODD snippet"):
        CODD(empty)


@pytest.mark.parametrize("at", np.linspace(0.0, 0.95, 12).tolist())
def test_corrupt_bytes_give_a_named_error_or_finite_frames(tmp_path, at):
    arrays = snippet_arrays()
    arrays["point_cloud"] = np.random.default_rng(0).normal(size=arrays["point_cloud"].shape).astype(np.float16)
    path = write_snippet(tmp_path / "noisy.hdf5", arrays)
    data = bytearray(path.read_bytes())
    start = int(at * len(data))
    data[start:start + 64] = np.random.default_rng(1).integers(0, 256, 64, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    try:
        with CODD(path) as dataset, warnings.catch_warnings():
            warnings.simplefilter("ignore", DatasetWarning)
            frames = [dataset[i] for i in range(FRAMES)]
    except DatasetError as error:
        assert "noisy.hdf5" in str(error)
    else:
        assert all(np.isfinite(cav.points).all() for frame in frames for cav in frame.cavs.values())


def _replace(path, key, make):
    """A snippet whose dataset ``key`` is made by ``make(handle, key, array)`` (the others as usual)."""
    arrays = snippet_arrays()
    with h5py.File(path, "w") as handle:
        for name, value in arrays.items():
            if name == key:
                make(handle, name, value)
            else:
                handle.create_dataset(name, data=value)
    return path


def _external_storage(handle, key, value, raw):
    value.tofile(raw)
    handle.create_dataset(key, shape=value.shape, dtype=value.dtype, external=[(str(raw), 0, h5py.h5f.UNLIMITED)])


def _virtual(handle, key, value, other):
    layout = h5py.VirtualLayout(shape=value.shape, dtype=value.dtype)
    layout[:] = h5py.VirtualSource(str(other), "data", shape=value.shape)
    handle.create_virtual_dataset(key, layout)


def _soft_through_external(handle, key, value, other):
    handle["elsewhere"] = h5py.ExternalLink(str(other), "/")
    handle[key] = h5py.SoftLink("/elsewhere/data")


@pytest.mark.parametrize("make, message", [
    (_external_storage, "external files"),
    (lambda handle, key, value, other: handle.__setitem__(key, h5py.ExternalLink(str(other), "data")),
     "external link"),
    (_virtual, "virtual"),
    (_soft_through_external, "external link"),
], ids=["external-storage", "external-link", "virtual", "soft-link-through-external-link"])
def test_data_outside_the_snippet_file_is_refused_before_reading(tmp_path, make, message):
    outside, root = tmp_path / "outside", tmp_path / "data"
    outside.mkdir()
    root.mkdir()
    other = outside / ("secret.bin" if make is _external_storage else "other.h5")
    if make is not _external_storage:
        with h5py.File(other, "w") as handle:
            handle.create_dataset("data", data=snippet_arrays()["point_cloud"])
    path = _replace(root / "s.hdf5", "point_cloud", lambda handle, key, value: make(handle, key, value, other))
    with pytest.raises(DatasetError, match=f"s.hdf5: .*point_cloud.*{message}"):
        CODD(path)


def test_soft_links_inside_the_file_are_followed_and_loops_refused(tmp_path):
    def inside(handle, key, value):
        handle.create_dataset("stored/clouds", data=value)
        handle[key] = h5py.SoftLink("/stored/clouds")

    assert CODD(_replace(tmp_path / "soft.hdf5", "point_cloud", inside))[0].cavs["0"].points.shape == (3, 4)

    def loop(handle, key, value):
        handle[key] = h5py.SoftLink("/other")
        handle["other"] = h5py.SoftLink(f"/{key}")

    with pytest.raises(DatasetError, match="loop.hdf5: point_cloud leads through more than 16 soft links"):
        CODD(_replace(tmp_path / "loop.hdf5", "point_cloud", loop))


@pytest.mark.parametrize("shapes, chunks, message", [
    ((FRAMES, VEHICLES, 10**8, PEDESTRIANS), (1, 1, 1 << 16, 4), "300000000 points in a frame"),
    ((1 << 20, 1, 64, PEDESTRIANS), (1 << 20, 1, 64, 4), "chunks .* of 536870912 bytes"),
    ((FRAMES, VEHICLES, POINTS, 10**9), None, "1000000000 pedestrians"),
    ((FRAMES, 10**4, POINTS, PEDESTRIANS), None, "10000 vehicles"),
], ids=["points", "chunk", "pedestrians", "vehicles"])
def test_declared_sizes_are_checked_before_allocating(tmp_path, shapes, chunks, message):
    frames, vehicles, points, pedestrians = shapes
    path = tmp_path / "huge.hdf5"
    with h5py.File(path, "w") as handle:  # chunked and never written: a tiny file declaring huge datasets
        handle.create_dataset("point_cloud", (frames, vehicles, points, 4), np.float16, chunks=chunks or True)
        handle.create_dataset("lidar_pose", (frames, vehicles, 6), np.float32, chunks=True)
        handle.create_dataset("vehicle_boundingbox", (frames, vehicles, 8), np.float32, chunks=True)
        handle.create_dataset("pedestrian_boundingbox", (frames, pedestrians, 8), np.float32, chunks=True)
    assert path.stat().st_size < 100_000
    with pytest.raises(DatasetError, match=f"huge.hdf5: .*{message}"):
        CODD(path)


@pytest.mark.parametrize("dtype, name", [(np.complex64, "complex64"), ([("a", "f4"), ("b", "f4")], r"\[\('a'")],
                         ids=["complex", "compound"])
def test_datasets_of_other_than_real_numbers_are_named(tmp_path, dtype, name):
    arrays = snippet_arrays()
    arrays["lidar_pose"] = np.zeros(arrays["lidar_pose"].shape, dtype)
    arrays["lidar_pose"][0, 0] = (1j if dtype is np.complex64 else (1.0, 2.0))
    with pytest.raises(DatasetError, match=f"bad.hdf5: dataset lidar_pose has dtype {name}.*real numbers"):
        CODD(write_snippet(tmp_path / "bad.hdf5", arrays))
