import pickle

import pytest
import torch
from torch import nn

from perception.models.checkpoint import (
    checkpoint_config,
    checkpoint_header,
    load_state,
    read_checkpoint,
    write_checkpoint,
)
from perception.models.config import load_preset


def tiny_checkpoint(path, **changes):
    """A checkpoint of a one-layer module with the lite preset's header, ``changes`` applied to its entries."""
    payload = {**checkpoint_header(load_preset("lite"), "sada", {}), "state_dict": nn.Linear(2, 1).state_dict(),
               "extra": {"epoch": 1}, **changes}
    write_checkpoint(path, payload)
    return path


def test_a_valid_checkpoint_reads_back(tmp_path):
    path = tiny_checkpoint(tmp_path / "ok.pt")
    checkpoint = read_checkpoint(path)
    assert checkpoint_config(checkpoint, path) == load_preset("lite")
    load_state(nn.Linear(2, 1), checkpoint, path)
    with pytest.raises(ValueError, match="ok.pt: weights do not fit"):
        load_state(nn.Linear(3, 1), checkpoint, path)


@pytest.mark.parametrize("changes, message", [
    ({"config": 5}, "'config' must be a dict, got int"),
    ({"fusion": ["sada"]}, "'fusion' must be a str, got list"),
    ({"fusion_options": [("kernel_size", 1)]}, "'fusion_options' must be a dict, got list"),
    ({"state_dict": [torch.zeros(2)]}, "'state_dict' must be a dict, got list"),
    ({"state_dict": {"weight": [1.0, 2.0]}}, "'state_dict' holds values that are not tensors"),
    ({"state_dict": {1: torch.zeros(2)}}, "'state_dict' has keys that are not strings"),
    ({"extra": "epoch 3"}, "'extra' must be a dict, got str"),
    ({"fusion": None, "format": "coopenv-detector/1"}, "'fusion' must be a str, got NoneType"),
], ids=["config-int", "fusion-list", "fusion-options-list", "state-dict-list", "state-dict-lists", "state-dict-keys",
        "extra-string", "fusion-none"])
def test_checkpoints_with_parts_of_the_wrong_type_are_named(tmp_path, changes, message):
    path = tiny_checkpoint(tmp_path / "bad.pt", **changes)
    with pytest.raises(ValueError, match=f"bad.pt: not a valid detector checkpoint for this project: {message}"):
        read_checkpoint(path)


@pytest.mark.parametrize("config_change", [{"backbone": [1, 2]}, {"anchors": 7}, {"anchors": [3]}])
def test_a_config_of_the_wrong_shape_is_named(tmp_path, config_change):
    path = tiny_checkpoint(tmp_path / "bad.pt", config={**load_preset("lite").to_dict(), **config_change})
    with pytest.raises(ValueError, match="bad.pt: not a valid detector checkpoint for this project: its config"):
        read_checkpoint(path)  # the config is checked with the rest of the file, before any caller builds from it


@pytest.mark.parametrize("content", [pickle.dumps({"format": "coopenv-detector/1", "hook": print}, protocol=2),
                                     b"not a checkpoint"], ids=["pickled-object", "garbage"])
def test_unsafe_or_corrupt_files_are_refused_without_the_unsafe_hint(tmp_path, content):
    (tmp_path / "bad.pt").write_bytes(content)
    with pytest.raises(ValueError, match="bad.pt: not a valid detector checkpoint for this project") as error:
        read_checkpoint(tmp_path / "bad.pt")
    for hint in ("weights_only", "will likely succeed", "add_safe_globals", "trust"):
        assert hint not in str(error.value)
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("changes, message", [({"fusion": "magic"}, "unknown fusion 'magic'"),
                                              ({"fusion_options": {"colour": "red"}}, "colour")],
                         ids=["unknown-fusion", "unknown-option"])
def test_a_detector_the_checkpoint_cannot_describe_is_named(tmp_path, changes, message):
    from perception.models.detector import CooperativeDetector

    path = tiny_checkpoint(tmp_path / "bad.pt", **changes)
    with pytest.raises(ValueError, match=f"bad.pt: not a valid detector checkpoint for this project: .*{message}"):
        CooperativeDetector.load(path)


def deflated_copy(source, target):
    """``source`` (a torch zip checkpoint) rewritten with every entry deflate-compressed, as a crafted file would be."""
    import zipfile

    with zipfile.ZipFile(source) as archive, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as out:
        for info in archive.infolist():
            out.writestr(info.filename, archive.read(info))
    return target


def test_a_compressed_checkpoint_is_refused_before_torch_inflates_it(tmp_path, monkeypatch):
    import perception.models.checkpoint as checkpoint

    path = deflated_copy(tiny_checkpoint(tmp_path / "ok.pt"), tmp_path / "deflated.pt")
    monkeypatch.setattr(checkpoint.torch, "load", lambda *a, **k: pytest.fail("torch.load ran on a crafted file"))
    with pytest.raises(ValueError, match="deflated.pt: not a valid detector checkpoint for this project: .*compressed"):
        read_checkpoint(path)


def test_a_checkpoint_over_the_size_bound_is_refused_before_it_is_read(tmp_path, monkeypatch):
    import perception.models.checkpoint as checkpoint

    path = tiny_checkpoint(tmp_path / "big.pt")
    monkeypatch.setattr(checkpoint, "MAX_DETECTOR_BYTES", 100)
    monkeypatch.setattr(checkpoint.torch, "load", lambda *a, **k: pytest.fail("torch.load ran on an oversized file"))
    with pytest.raises(ValueError, match="big.pt: not a valid detector checkpoint for this project: .*more than the "
                                         "100 bytes"):
        read_checkpoint(path)


def test_a_fifo_given_as_a_checkpoint_is_refused_instead_of_waited_on(tmp_path):
    import os
    import threading

    fifo = tmp_path / "pipe.pt"
    os.mkfifo(fifo)
    outcome = []
    reader = threading.Thread(target=lambda: outcome.append(_error_of(read_checkpoint, fifo)), daemon=True)
    reader.start()
    reader.join(5)
    if reader.is_alive():  # the old code blocks in open(): give it an end of file so the thread finishes
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        reader.join(5)
        pytest.fail("read_checkpoint waited on a FIFO")
    assert isinstance(outcome[0], ValueError) and "pipe.pt: not a valid detector checkpoint" in str(outcome[0])
    assert "not a regular file" in str(outcome[0])


def _error_of(function, *args):
    """The exception ``function(*args)`` raises, or None."""
    try:
        function(*args)
    except Exception as error:
        return error
    return None


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_a_checkpoint_with_non_finite_weights_is_refused_naming_the_tensor(tmp_path, value):
    state = nn.Linear(2, 1).state_dict()
    state["weight"][0, 1] = value
    path = tiny_checkpoint(tmp_path / "nan.pt", state_dict=state)
    with pytest.raises(ValueError, match="nan.pt: not a valid detector checkpoint for this project: .*'weight'.*NaN or "
                                         "infinite"):
        read_checkpoint(path)


@pytest.mark.parametrize("field, change", [
    ("pfn_channels", {"pfn_channels": 2**21}),
    ("backbone.num_filters",
     {"backbone": {**load_preset("lite").to_dict()["backbone"], "num_filters": [32, 64, 2**20]}}),
    ("yaws", {"anchors": [{**load_preset("lite").to_dict()["anchors"][0], "yaws": [0.0] * 100_000}]}),
], ids=["pfn-channels", "num-filters", "yaws"])
def test_a_checkpoint_describing_a_huge_detector_is_refused_before_it_is_built(tmp_path, monkeypatch, field, change):
    from perception.models.detector import CooperativeDetector

    path = tiny_checkpoint(tmp_path / "huge.pt", config={**load_preset("lite").to_dict(), **change})
    monkeypatch.setattr(CooperativeDetector, "__init__", lambda *a, **k: pytest.fail("the detector was built"))
    with pytest.raises(ValueError, match=f"huge.pt: not a valid detector checkpoint for this project: .*{field}"):
        read_checkpoint(path)


def test_a_bad_config_is_reported_with_one_prefix(tmp_path):
    from perception.models.detector import CooperativeDetector

    path = tiny_checkpoint(tmp_path / "bad.pt", config={**load_preset("lite").to_dict(), "anchors": 7})
    with pytest.raises(ValueError) as error:
        CooperativeDetector.load(path)
    assert str(error.value).count("not a valid detector checkpoint") == 1, str(error.value)
    assert "its config is bad" in str(error.value)
