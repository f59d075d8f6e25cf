import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from perception.datasets.common import DatasetError, DatasetWarning, count_points_in_boxes
from perception.datasets.opv2v import OPV2V, read_pcd, write_frame, write_pcd
from perception.datasets.scene import CAV, Frame, Objects
from perception.utils.geometry import pose_matrix, transform_points


def synthetic_frame(timestamp=0.3, seed=0) -> Frame:
    """Three CAVs (two named by string ids, one by an integer id without an own box), vehicles and
    pedestrians each seen by at least one CAV, and one object nobody sees."""
    rng = np.random.default_rng(seed)

    def cloud(n):
        points = rng.uniform(-30, 30, (n, 4)).astype(np.float32)
        points[:, 3] = rng.uniform(0, 1, n)
        return points

    cavs = {
        "cav_a": CAV("cav_a", pose_matrix(1.0, 2.0, 1.8, yaw=0.3), cloud(500), speed=8.5, object_id=10),
        "cav_b": CAV("cav_b", pose_matrix(20, -3, 1.9, roll=0.01, pitch=-0.02, yaw=2.0), cloud(300), 3.0, 11),
        "7": CAV("7", pose_matrix(-15, 8, 2.0, yaw=-1.2), cloud(50), speed=0.0),
    }
    boxes = [[1, 2, 0.8, 4, 2, 1.6, 0.3], [20, -3, 0.85, 4.5, 2, 1.7, 2.0], [5, 5, 0.9, 0.6, 0.6, 1.8, 1.0],
             [30, 4, 0.8, 4.2, 1.9, 1.5, -3.0], [-8, -6, 0.9, 0.5, 0.7, 1.7, 0.0], [90, 90, 1, 4, 2, 1.5, 0]]
    objects = Objects(boxes=boxes, classes=[0, 0, 1, 0, 1, 0], ids=[10, 11, 12, 13, 14, 15],
                      num_points=[[0, 7, 0], [3, 0, 1], [4, 2, 0], [0, 0, 9], [1, 0, 0], [0, 0, 0]])
    return Frame(timestamp, cavs, objects)


def assert_frames_match(read: Frame, original: Frame, atol=1e-9):
    assert set(read.cavs) == set(original.cavs)
    for cav_id, cav in original.cavs.items():
        got = read.cavs[cav_id]
        np.testing.assert_allclose(got.points, cav.points, atol=atol)
        np.testing.assert_allclose(got.pose, cav.pose, atol=1e-9)
        assert got.speed == pytest.approx(cav.speed) and got.object_id == cav.object_id
    assert read.timestamp == pytest.approx(original.timestamp)
    keep = original.objects.visible | np.isin(original.objects.ids, [c.object_id for c in original.cavs.values()])
    order = np.argsort(original.objects.ids[keep])
    np.testing.assert_array_equal(read.objects.ids, original.objects.ids[keep][order])
    np.testing.assert_array_equal(read.objects.classes, original.objects.classes[keep][order])
    np.testing.assert_allclose(read.objects.boxes, original.objects.boxes[keep][order], atol=1e-9)
    columns = [list(original.cavs).index(cav_id) for cav_id in read.cavs]
    np.testing.assert_array_equal(read.objects.num_points, original.objects.num_points[keep][order][:, columns])


@pytest.mark.parametrize("encoding", ["binary_compressed", "binary", "ascii"])
def test_write_then_read_reproduces_the_frame(tmp_path, encoding):
    frame = synthetic_frame()
    write_frame(frame, tmp_path / "scene", encoding=encoding)
    assert sorted(os.listdir(tmp_path / "scene")) == ["10", "11", "7"]  # folders are object ids, as in OPV2V
    read = OPV2V(tmp_path / "scene")[0]
    assert_frames_match(read, frame, atol=1e-7 if encoding == "ascii" else 0.0)
    assert list(read.cavs) == ["7", "cav_a", "cav_b"]  # ego first: the lowest folder number
    assert 15 not in read.objects.ids  # an object no CAV sees is not stored, as in OPV2V


def test_written_files_follow_the_opv2v_conventions(tmp_path):
    frame = synthetic_frame()
    write_frame(frame, tmp_path, object_speeds={13: 5.0})
    content = yaml.safe_load((tmp_path / "11" / "000006.yaml").read_text())  # tick 6 = 0.3 s
    assert content["cav_id"] == "cav_b" and content["ego_speed"] == pytest.approx(3.0 * 3.6)
    assert sorted(content["vehicles"]) == [10] and sorted(content["pedestrians"]) == [12]  # seen by cav_b
    own = content["ego_vehicle"][11]
    assert own["extent"] == pytest.approx([2.25, 1.0, 0.85])  # half sizes
    np.testing.assert_allclose(np.add(own["location"], own["center"]), [20, 3, 0.85])  # y mirrored
    assert own["angle"][1] == pytest.approx(-np.degrees(2.0)) and own["speed"] == pytest.approx(3.0 * 3.6)
    x, y, z, roll, yaw, pitch = content["lidar_pose"]
    assert (x, y, z) == pytest.approx((20, 3, 1.9)) and roll == pytest.approx(np.degrees(0.01))
    assert yaw == pytest.approx(-np.degrees(2.0)) and pitch == pytest.approx(np.degrees(0.02))
    assert yaml.safe_load((tmp_path / "7" / "000006.yaml").read_text())["vehicles"][13]["speed"] == pytest.approx(18)
    points = read_pcd(tmp_path / "7" / "000006.pcd")
    np.testing.assert_array_equal(points[:, 1], -frame.cavs["7"].points[:, 1])  # clouds are left-handed


def write_carla_cav(folder, stamp, content, points):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stamp}.yaml").write_text(yaml.safe_dump(content))
    write_pcd(folder / f"{stamp}.pcd", points)


def test_a_box_at_known_carla_coordinates_reads_back_right(tmp_path):
    carla_points = np.array([[5.0, 2.0, -1.0, 0.5], [20, 0, 0, 0.1]], np.float32)
    vehicle = {"location": [20.0, 5.0, 0.0], "center": [0.1, 0.2, 0.75], "extent": [2.0, 1.0, 0.75],
               "angle": [0.0, 30.0, 0.0], "speed": 20.0}
    write_carla_cav(tmp_path / "641", "000068", {"lidar_pose": [10, 5, 1.8, 0, 90, 0], "ego_speed": 36.0,
                                                 "vehicles": {650: vehicle}}, carla_points)
    write_carla_cav(tmp_path / "650", "000068", {"lidar_pose": [20, 5, 1.8, 0, 30, 0], "ego_speed": 0.0,
                                                 "vehicles": {641: dict(vehicle, location=[10, 5, 0])}},
                    np.zeros((0, 4), np.float32))
    frame = OPV2V(tmp_path)[0]
    assert frame.timestamp == pytest.approx(3.4) and list(frame.cavs) == ["641", "650"]
    ego = frame.cavs["641"]
    assert ego.speed == pytest.approx(10.0) and ego.object_id == 641 and frame.cavs["650"].object_id == 650
    # CARLA (20 + 0.1, 5 + 0.2, 0 + 0.75), full size 4 x 2 x 1.5, yaw 30 deg clockwise -> internal y and yaw negated.
    np.testing.assert_allclose(frame.objects.boxes[1], [20.1, -5.2, 0.75, 4.0, 2.0, 1.5, -np.pi / 6], atol=1e-12)
    # The LiDAR sits at CARLA (10, 5, 1.8) facing +y (yaw 90); its point 5 m ahead and 2 m to the right is at
    # CARLA (8, 10, 0.8), internal (8, -10, 0.8).
    np.testing.assert_allclose(transform_points(ego.points, ego.pose)[0, :3], [8, -10, 0.8], atol=1e-6)
    assert ego.points[0, 3] == pytest.approx(0.5)
    # No stored counts: 641's one point inside 650's box is counted; 650 has no points but lists 641 (>= 1).
    np.testing.assert_array_equal(frame.objects.num_points, [[0, 1], [1, 0]])


def test_split_folders_timestamps_and_indexing(tmp_path):
    for scenario, ticks in (("2021_08_20", (68, 70, 72)), ("2021_08_21", (100, 102))):
        for tick in ticks:
            write_frame(synthetic_frame(tick / 20, seed=tick), tmp_path / scenario)
    (tmp_path / "2021_08_20" / "10" / "000068_additional.yaml").write_text("junk: [")  # ignored
    (tmp_path / "2021_08_20" / "data_protocol.yaml").write_text("world: {}")  # not a CAV folder
    dataset = OPV2V(tmp_path)
    assert dataset.scenarios == ["2021_08_20", "2021_08_21"] and len(dataset) == 5
    assert dataset.timestamps("2021_08_20") == ["000068", "000070", "000072"]
    assert [f.timestamp for f in dataset] == pytest.approx([3.4, 3.5, 3.6, 5.0, 5.1])
    assert dataset[-1].timestamp == pytest.approx(5.1) and dataset[3].timestamp == pytest.approx(5.0)
    assert_frames_match(dataset.frame("2021_08_21", 1), synthetic_frame(5.1, seed=102))
    assert len(OPV2V(tmp_path / "2021_08_21")) == 2  # a single scenario as the root
    with pytest.raises(IndexError):
        dataset[5]
    with pytest.raises(KeyError, match="no scenario"):
        dataset.frame("nope", 0)


def test_count_points_in_boxes_matches_a_direct_test():
    rng = np.random.default_rng(3)
    points = rng.uniform(-20, 20, (4000, 3))
    boxes = np.column_stack([rng.uniform(-15, 15, (40, 3)), rng.uniform(0.5, 9, (40, 3)), rng.uniform(-4, 4, 40)])
    delta = points[:, None, :] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    inside = ((np.abs(c * delta[..., 0] + s * delta[..., 1]) <= boxes[:, 3] / 2)
              & (np.abs(-s * delta[..., 0] + c * delta[..., 1]) <= boxes[:, 4] / 2)
              & (np.abs(delta[..., 2]) <= boxes[:, 5] / 2))
    expected = inside.sum(axis=0)
    assert expected.sum() > 100
    np.testing.assert_array_equal(count_points_in_boxes(points, boxes), expected)
    assert count_points_in_boxes(np.zeros((0, 4)), boxes).tolist() == [0] * 40
    with pytest.raises(ValueError, match="boxes"):
        count_points_in_boxes(points, boxes[:, :6])


# ------------------------------------------------------------------------------------------- bad input


@pytest.fixture
def scene(tmp_path):
    write_frame(synthetic_frame(), tmp_path / "scene", encoding="binary")
    return tmp_path / "scene"


def test_missing_root_and_empty_root(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        OPV2V(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="no OPV2V scenario"):
        OPV2V(tmp_path)


def test_missing_point_cloud_is_named(scene):
    (scene / "11" / "000006.pcd").unlink()
    with pytest.raises(DatasetError, match=r"missing point cloud .*11.*000006\.pcd"):
        OPV2V(scene)[0]


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed", "ascii"])
@pytest.mark.parametrize("keep", [0.3, 0.9])
def test_truncated_point_clouds_are_named(tmp_path, encoding, keep):
    path = write_pcd(tmp_path / "cloud.pcd", np.ones((1000, 4), np.float32), encoding)
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(DatasetError, match="cloud.pcd"):
        read_pcd(path)


@pytest.mark.parametrize("content", [b"", b"\x00\xff garbage \x89PNG" * 50, b"VERSION 0.7\nFIELDS x y\nDATA binary\n",
                                     b"VERSION 0.7\nFIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\n"
                                     b"HEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"])
def test_corrupt_point_clouds_are_named(tmp_path, content):
    (tmp_path / "bad.pcd").write_bytes(content)
    with pytest.raises(DatasetError, match="bad.pcd"):
        read_pcd(tmp_path / "bad.pcd")


def pcd_bytes(points: int, data: str, body: bytes, fields="x y z intensity", sizes="4 4 4 4", types="F F F F",
              counts="1 1 1 1") -> bytes:
    header = (f"VERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\nWIDTH {points}\n"
              f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n")
    return header.encode() + body


def compressed_body(points: np.ndarray, declared: int | None = None) -> bytes:
    import struct

    import lzf

    columns = b"".join(np.ascontiguousarray(points[:, i]).tobytes() for i in range(points.shape[1]))
    packed = lzf.compress(columns)
    return struct.pack("II", len(packed), len(columns) if declared is None else declared) + packed


TEN = np.arange(40, dtype=np.float32).reshape(10, 4)


@pytest.mark.parametrize("content, message", [
    (pcd_bytes(5, "binary", TEN.tobytes()), "longer than its header says: .* 5 points of 16 bytes, .* 160 bytes"),
    (pcd_bytes(0, "binary", TEN.tobytes()), "longer than its header says"),
    (pcd_bytes(5, "binary_compressed", compressed_body(TEN)), "5 points .* the compressed data holds 160 bytes"),
    (pcd_bytes(10, "binary_compressed", compressed_body(TEN, 2**32 - 1)), "compressed data holds 4294967295 bytes"),
    (pcd_bytes(5, "ascii", b"".join(b"%g %g %g %g\n" % tuple(row) for row in TEN)),
     "longer than its header says: the header announces 5 points, the data holds 10"),
    (pcd_bytes(10, "binary", TEN.tobytes(), fields="x y z"), "do not match the fields: 3 FIELDS, 4 SIZE"),
    (pcd_bytes(10, "binary", TEN.tobytes(), sizes="4 4 4", types="F F F", counts="1 1 1"),
     "do not match the fields: 4 FIELDS, 3 SIZE, 3 TYPE, 3 COUNT"),
    (pcd_bytes(1, "binary", TEN.tobytes(), counts="1 1 1 100000000"), "100000003 values per point"),
    (pcd_bytes(2**30, "binary", TEN.tobytes()), "1073741824 points, more than"),
], ids=["binary-more-points", "binary-points-0", "compressed-more-points", "compressed-declares-4GB",
        "ascii-more-points", "fewer-fields", "more-fields", "huge-count", "huge-points"])
def test_pcd_headers_that_disagree_with_their_data_are_refused(tmp_path, content, message):
    (tmp_path / "bad.pcd").write_bytes(content)
    with pytest.raises(DatasetError, match=f"bad.pcd: .*{message}"):
        read_pcd(tmp_path / "bad.pcd")
    (tmp_path / "good.pcd").write_bytes(pcd_bytes(10, "binary_compressed", compressed_body(TEN)))
    np.testing.assert_array_equal(read_pcd(tmp_path / "good.pcd"), TEN)


def test_non_finite_points_are_dropped_with_a_warning(tmp_path):
    points = np.ones((10, 4), np.float32)
    points[2, 0], points[5, 2] = np.nan, np.inf
    path = tmp_path / "nan.pcd"
    with open(path, "wb") as handle:  # write_pcd refuses NaN, so build the file by hand
        handle.write(b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 10\n"
                     b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA binary\n" + points.tobytes())
    with pytest.warns(DatasetWarning, match=r"nan.pcd: dropped 2 of 10 points"):
        assert read_pcd(path).shape == (8, 4)


def test_empty_cloud_gives_a_cav_without_points(tmp_path):
    frame = synthetic_frame()
    cavs = dict(frame.cavs, cav_a=CAV("cav_a", frame.cavs["cav_a"].pose, np.zeros((0, 4)), 8.5, 10))
    write_frame(Frame(frame.timestamp, cavs, frame.objects), tmp_path)
    assert OPV2V(tmp_path)[0].cavs["cav_a"].points.shape == (0, 4)


@pytest.mark.parametrize("text, message", [
    ("lidar_pose: [1, 2\nvehicles: {}", "unreadable yaml"),
    ("- just\n- a list", "mapping"),
    ("ego_speed: 1.0", "no lidar_pose"),
    ("lidar_pose: [1, 2, 3]", "lidar_pose"),
    ("lidar_pose: [0, 0, 0, 0, 0, .nan]", "NaN"),
    ("lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {5: {location: [0, 0, 0], center: [0, 0, 0], angle: [0, 0, 0]}}",
     "extent"),
    ("lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {car: {location: [0, 0, 0], center: [0, 0, 0], extent: [1, 1, 1], "
     "angle: [0, 0, 0]}}", "not an integer"),
    ("lidar_pose: !!python/object/apply:os.system ['echo unsafe']", "unreadable yaml"),
])
def test_bad_yaml_is_named(scene, text, message):
    (scene / "11" / "000006.yaml").write_text(text)
    with pytest.raises(DatasetError, match=message) as error:
        OPV2V(scene)[0]
    assert "000006.yaml" in str(error.value)


ENTRY = "location: [0, 0, 0], center: [0, 0, 0], extent: [1, 1, 1], angle: [0, 0, 0]"


@pytest.mark.parametrize("text, message", [
    (f"lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {{{2**70}: {{{ENTRY}}}}}", f"object id {2**70} is out of range"),
    (f"lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {{5: {{{ENTRY}, lidar_points: many}}}}",
     "lidar_points must be a whole number .* got 'many'"),
    (f"lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {{5: {{{ENTRY}, lidar_points: 1.0e+30}}}}",
     "lidar_points must be a whole number .* got 1e\\+30"),
    (f"lidar_pose: [0, 0, 0, 0, 0, 0]\nvehicles: {{5: {{{ENTRY}, lidar_points: 2.5}}}}", "lidar_points"),
], ids=["huge-object-id", "lidar-points-word", "lidar-points-1e30", "lidar-points-fraction"])
def test_yaml_values_of_the_wrong_kind_or_range_are_named(scene, text, message):
    (scene / "11" / "000006.yaml").write_text(text)
    with pytest.raises(DatasetError, match=f"000006.yaml: {message}"):
        OPV2V(scene)[0]


def alias_bomb(levels: int = 8, key: str = "lidar_pose") -> str:
    """A few hundred bytes of yaml whose anchors and aliases expand to 10 ** levels numbers, under ``key``."""
    lines = ["a0: &a0 [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]"]
    lines += [f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 10) + "]" for k in range(1, levels)]
    return "\n".join(lines) + f"\n{key}: *a{levels - 1}\n"


@pytest.mark.parametrize("text, message", [
    (alias_bomb(), "expands .* to more than 1000000 nodes"),
    ("lidar_pose: &a [0, 0, 0, 0, 0, *a]", "alias refers to a node that contains it"),
    ("lidar_pose: " + "[" * 40 + "]" * 40, "nested deeper than 32 levels"),
], ids=["alias-bomb", "recursive-alias", "deep-nesting"])
def test_yaml_that_expands_past_the_bounds_is_refused_before_it_is_built(scene, text, message):
    (scene / "11" / "000006.yaml").write_text(text)
    assert len(text) < 2048
    with pytest.raises(DatasetError, match=f"000006.yaml: .*{message}"):
        OPV2V(scene)[0]


def test_yaml_with_a_few_aliases_still_reads(scene):
    path = scene / "11" / "000006.yaml"
    content = yaml.safe_load(path.read_text())
    content["predicted_ego_pos"] = content["true_ego_pos"]  # one list twice: the dumper writes an alias
    text = yaml.safe_dump(content)
    assert "*id" in text
    path.write_text(text)
    assert OPV2V(scene)[0].cavs["cav_b"].object_id == 11


def test_cav_folder_without_yaml_is_skipped_with_a_warning(scene):
    for name in os.listdir(scene / "11"):
        if name.endswith(".yaml"):
            (scene / "11" / name).unlink()
    with pytest.warns(DatasetWarning, match=r"11: CAV folder without"):
        dataset = OPV2V(scene)
    assert sorted(dataset[0].cavs) == ["7", "cav_a"]


def test_links_leading_outside_the_root_are_refused(tmp_path, scene):
    outside = tmp_path / "elsewhere.yaml"
    outside.write_text((scene / "11" / "000006.yaml").read_text())
    (scene / "11" / "000006.yaml").unlink()
    (scene / "11" / "000006.yaml").symlink_to(outside)
    with pytest.raises(DatasetError, match="outside the dataset root"):
        OPV2V(scene)[0]


def test_a_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    from pypcd4 import PointCloud

    def broken_save(self, handle, encoding=None):
        handle.write(b"VERSION 0.7\n")
        raise OSError("disk full")

    monkeypatch.setattr(PointCloud, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_pcd(tmp_path / "cloud.pcd", np.ones((3, 4)))
    assert os.listdir(tmp_path) == []


def test_writer_rejects_what_opv2v_cannot_hold(tmp_path):
    frame = synthetic_frame(timestamp=0.33)
    with pytest.raises(ValueError, match="multiple of 0.05"):
        write_frame(frame, tmp_path)
    nameless = Frame(0.0, {"ego": CAV("ego", np.eye(4), np.zeros((0, 4)))})
    with pytest.raises(ValueError, match="folder"):
        write_frame(nameless, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="encoding"):
            write_pcd(tmp_path / "x.pcd", np.ones((1, 4)), "zip")


def test_reads_intensity_from_open3d_packed_colours(tmp_path):
    # OPV2V clouds come from Open3D: ascii, FIELDS x y z rgb with rgb a float whose bits pack (r, g, b), r =
    # round(255 * intensity); 128 (r >= 128: a normal float) and 51 (a subnormal one).
    packed = (np.array([128, 51], np.uint32) << 16).view(np.float32)
    rows = "".join(f"{x} 2.5 -1 {value:.10g}\n" for x, value in zip((1.0, 3.0), packed, strict=True))
    (tmp_path / "open3d.pcd").write_text("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
                                         "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
                                         "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n" + rows)
    np.testing.assert_allclose(read_pcd(tmp_path / "open3d.pcd"), [[1, 2.5, -1, 128 / 255], [3, 2.5, -1, 51 / 255]],
                               rtol=1e-6)


def test_package_exports_the_readers():
    import perception.datasets as datasets

    assert datasets.OPV2V is OPV2V and datasets.write_frame is write_frame
    assert datasets.CODD.__name__ == "CODD"


def test_readers_benchmark_runs_small():
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "readers.py"
    arguments = ["--frames", "2", "--repeats", "1", "--points", "500", "--codd-points", "500", "--ascii"]
    result = subprocess.run([sys.executable, str(script), *arguments], capture_output=True, text=True, timeout=300,
                            check=True)
    rows = [line for line in result.stdout.splitlines() if line.startswith("| OPV2V") or line.startswith("| CODD")]
    assert len(rows) == 4 and all(float(row.split("|")[5]) > 0 for row in rows)
