import json
import os
from concurrent.futures import ThreadPoolExecutor

import pytest

from perception.datasets.common import DatasetError
from perception.datasets.opv2v import write_frame
from perception.datasets.recordings import MANIFEST, MAX_MANIFEST_BYTES, open_recording, read_manifest
from tests.perception.test_codd import FRAMES, write_snippet
from tests.perception.test_opv2v import assert_frames_match, synthetic_frame


def write_export(folder, episodes):
    """An export folder: ``episodes`` maps a name to whether it is complete; each has two frames on disk."""
    for k, name in enumerate(episodes):
        for t in range(2):
            write_frame(synthetic_frame(timestamp=t / 10, seed=k), folder / name)
    manifest = {"episodes": [{"name": name, "seed": k, "frames": 2, "complete": complete}
                             for k, (name, complete) in enumerate(episodes.items())]}
    (folder / MANIFEST).write_text(json.dumps(manifest))
    return folder


def test_each_kind_of_recording_is_recognised(tmp_path):
    kind, reader, episodes = open_recording(write_snippet(tmp_path / "m1v3p2s0.hdf5"))
    assert kind == "codd" and episodes == ["m1v3p2s0"] and reader.episode_length("m1v3p2s0") == FRAMES
    write_frame(synthetic_frame(), tmp_path / "opv2v" / "town")
    kind, reader, episodes = open_recording(tmp_path / "opv2v")
    assert kind == "opv2v" and episodes == ["town"]
    write_export(tmp_path / "split" / "a", {"ep_0": True, "ep_1": False})
    write_export(tmp_path / "split" / "b", {"ep_0": False})
    kind, reader, episodes = open_recording(tmp_path / "split" / "a")
    assert kind == "export" and episodes == ["ep_0"]  # complete episodes only
    kind, reader, episodes = open_recording(tmp_path / "split")
    assert kind == "exports" and episodes == ["a/ep_0"] and reader.episode_length("a/ep_0") == 2
    assert_frames_match(reader.frame("a/ep_0", 1), synthetic_frame(timestamp=0.1, seed=0))
    with pytest.raises(DatasetError, match="no complete episode yet"):
        open_recording(tmp_path / "split" / "b")
    with pytest.raises(FileNotFoundError, match="no recording"):
        open_recording(tmp_path / "missing")


def test_complete_episodes_need_their_frames(tmp_path):
    export = write_export(tmp_path / "export", {"ep_0": True})
    manifest = json.loads((export / MANIFEST).read_text())
    manifest["episodes"].append({"name": "ep_9", "seed": 9, "complete": True})
    (export / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match=r"without frames on disk: \['ep_9'\]"):
        open_recording(export)


@pytest.mark.parametrize("manifest, message", [
    ("{not json", "unreadable manifest"),
    ("[1, 2]", "mapping with a list of episodes"),
    ({"episodes": [{"name": "../ep_0", "seed": 0, "complete": True}]}, "not a plain folder name"),
    ({"episodes": [{"name": ".hidden", "seed": 0, "complete": True}]}, "not a plain folder name"),
    ({"episodes": [{"name": "ep_0", "seed": 0, "complete": True}] * 2}, "listed twice"),
    ({"episodes": [{"name": "ep_0", "seed": 0, "complete": "yes"}]}, "'complete' must be True or False"),
    ({"episodes": [{"name": "ep_0", "seed": True, "complete": True}]}, "'seed' must be an integer >= 0"),
    ({"episodes": [{"name": "ep_0", "seed": -1, "complete": True}]}, "'seed' must be an integer >= 0"),
    ({"episodes": [{"name": "ep_0", "seed": 0, "frames": 2.0, "complete": True}]}, "'frames' must be an integer"),
    ("[" * 100_000, "unreadable manifest"),
], ids=["json", "mapping", "parent", "hidden", "twice", "complete", "seed-bool", "seed-negative", "frames", "deep"])
def test_a_bad_manifest_is_refused_naming_the_file(tmp_path, manifest, message):
    export = write_export(tmp_path / "export", {"ep_0": True})
    (export / MANIFEST).write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    with pytest.raises(DatasetError, match=message) as error:
        read_manifest(export)
    assert str(export / MANIFEST) in str(error.value)


def test_a_manifest_or_episode_linked_outside_the_export_is_refused(tmp_path):
    export = write_export(tmp_path / "export", {"ep_0": True})
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text((export / MANIFEST).read_text())
    (export / MANIFEST).unlink()
    (export / MANIFEST).symlink_to(elsewhere)
    with pytest.raises(DatasetError, match="outside the dataset root"):
        open_recording(export)
    (export / MANIFEST).unlink()
    os.replace(elsewhere, export / "kept.json")
    (export / MANIFEST).symlink_to("kept.json")  # a link that stays inside is fine
    assert read_manifest(export)["episodes"][0]["name"] == "ep_0"
    os.replace(export / "ep_0", tmp_path / "ep_0")
    (export / "ep_0").symlink_to(tmp_path / "ep_0", target_is_directory=True)
    with pytest.raises(DatasetError, match="outside the dataset root"):
        read_manifest(export)


def test_an_oversize_manifest_is_refused_before_it_is_read(tmp_path):
    export = write_export(tmp_path / "export", {"ep_0": True})
    with open(export / MANIFEST, "r+b") as handle:
        handle.truncate(MAX_MANIFEST_BYTES + 1)  # sparse: nothing is written
    with pytest.raises(DatasetError, match=f"{MAX_MANIFEST_BYTES + 1} bytes, over the limit") as error:
        open_recording(export)
    assert str(export / MANIFEST) in str(error.value)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
def test_a_fifo_manifest_is_refused_without_blocking(tmp_path):
    export = write_export(tmp_path / "export", {"ep_0": True})
    (export / MANIFEST).unlink()
    os.mkfifo(export / MANIFEST)
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(open_recording, export)
        try:
            error = future.exception(timeout=20)
        except TimeoutError:
            os.close(os.open(export / MANIFEST, os.O_WRONLY | os.O_NONBLOCK))  # release the blocked reader
            pytest.fail("opening a recording whose manifest is a FIFO blocked")
    assert isinstance(error, DatasetError) and "must be a regular file" in str(error)
    assert str(export / MANIFEST) in str(error)


def test_a_manifest_linked_to_a_huge_file_outside_is_refused_before_it_is_opened(tmp_path, monkeypatch):
    export = write_export(tmp_path / "export", {"ep_0": True})
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as handle:
        handle.truncate(1 << 30)  # 1 GiB, sparse: nothing is written
    (export / MANIFEST).unlink()
    (export / MANIFEST).symlink_to(huge)
    opened = []
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: opened.append(path) or real_open(path, *a, **k))
    with pytest.raises(DatasetError, match="outside the dataset root") as error:
        read_manifest(export)
    assert str(export / MANIFEST) in str(error.value) and opened == []  # refused by its path, never read
    monkeypatch.undo()
    os.replace(huge, export / "huge.json")
    (export / MANIFEST).unlink()
    (export / MANIFEST).symlink_to("huge.json")  # linked inside the export, it is still bounded
    with pytest.raises(DatasetError, match=f"{1 << 30} bytes, over the limit"):
        read_manifest(export)
