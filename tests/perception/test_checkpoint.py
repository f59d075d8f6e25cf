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
    checkpoint = read_checkpoint(path)
    with pytest.raises(ValueError, match="bad.pt: not a valid detector checkpoint for this project: its config"):
        checkpoint_config(checkpoint, path)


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
