"""Detector presets and configs: every value of the wrong type or out of range is refused with a ValueError
naming the file and the key, and the YAML reader stays within its bounds."""

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from perception.models.config import AnchorClass, BackboneConfig, DetectorConfig, load_preset, preset_names
from tests.perception.test_opv2v import alias_bomb

ROOT = Path(__file__).resolve().parents[2]


def write_preset(folder: Path, **changes) -> Path:
    """The lite preset with ``changes`` (``backbone_*`` and ``anchor_*`` keys go into the backbone and the
    first anchor class) as a YAML file in ``folder``."""
    data = yaml.safe_load((ROOT / "perception" / "configs" / "lite.yaml").read_text())
    for key, value in changes.items():
        if key.startswith("backbone_"):
            data["backbone"][key.removeprefix("backbone_")] = value
        elif key.startswith("anchor_"):
            data["anchors"][0][key.removeprefix("anchor_")] = value
        else:
            data[key] = value
    path = folder / "custom.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_shipped_presets_load_and_round_trip():
    for name in preset_names():
        config = load_preset(name)
        assert DetectorConfig.from_dict(config.to_dict()) == config
        hash(config)  # every list became a tuple
    listed = dataclasses.replace(load_preset("lite"), pillar_size=[0.4, 0.4], own_vehicle=[-2, -1, 3, 1])
    assert listed.pillar_size == (0.4, 0.4) and listed.own_vehicle == (-2.0, -1.0, 3.0, 1.0)


@pytest.mark.parametrize("changes, message", [
    ({"pillar_size": "big"}, r"pillar_size must be a list of 2 numbers, got 'big'"),
    ({"pillar_size": [0.4, -0.4]}, r"pillar_size\[1\] must be a finite number > 0, got -0.4"),
    ({"pillar_size": [0.4, "0.4"]}, r"pillar_size\[1\] must be a finite number, got '0.4'"),
    ({"point_range": [-32.0, -32.0, -3.0, 32.0, 32.0]}, r"point_range must be a list of 6 numbers"),
    ({"point_range": [float("nan"), -32.0, -3.0, 32.0, 32.0, 1.0]}, r"point_range\[0\] must be a finite number"),
    ({"point_range": [-32.0, -32.0, -3.0, float("inf"), 32.0, 1.0]}, r"point_range\[3\] must be a finite number"),
    ({"point_range": [-1000.0, -1000.0, -3.0, 1000.0, 1000.0, 1.0]}, r"more than 4194304 cells"),
    ({"max_cav": 0}, r"max_cav must be an integer >= 1, got 0"),
    ({"max_cav": 2.5}, r"max_cav must be an integer >= 1, got 2.5"),
    ({"max_pillars_test": -1}, r"max_pillars_test must be an integer >= 1, got -1"),
    ({"shrink_channels": True}, r"shrink_channels must be an integer >= 0, got True"),
    ({"compression_ratio": 3}, r"compression_ratio 3 must divide the channels it compresses"),
    ({"compression_ratio": -4}, r"compression_ratio must be an integer >= 0"),
    ({"align_to_world": "true"}, r"align_to_world must be True or False, got 'true'"),
    ({"communication_range": -70.0}, r"communication_range must be a finite number > 0"),
    ({"communication_range": float("nan")}, r"communication_range must be a finite number"),
    ({"score_threshold": 1.5}, r"score_threshold must be a finite number from 0 to 1, got 1.5"),
    ({"own_vehicle": [2.95, -1.1, -1.95, 1.1]}, r"own_vehicle must be \(x_min, y_min, x_max, y_max\)"),
    ({"own_vehicle": [1.0, 2.0]}, r"own_vehicle must be a list of 4 numbers"),
    ({"name": 5}, r"name must be a non-empty string, got 5"),
    ({"anchors": 7}, r"anchors must be a list of mappings"),
    ({"backbone": [1, 2]}, r"backbone must be a mapping"),
    ({"anchor_size": [3.9, -1.6, 1.56]}, r"anchor class 'vehicle' size\[1\] must be a finite number > 0"),
    ({"anchor_yaws": []}, r"anchor class 'vehicle' yaws must be a list of one or more numbers"),
    ({"anchor_negative": 0.7}, r"anchor class 'vehicle' negative must be a finite number from 0 to 0.6"),
    ({"anchor_label": "0"}, r"anchor class 'vehicle' label must be an integer >= 0"),
    ({"anchor_colour": "red"}, r"unexpected keyword argument 'colour'"),
    ({"backbone_num_filters": [32, "64", 96]}, r"backbone.num_filters\[1\] must be an integer >= 1, got '64'"),
    ({"backbone_layer_strides": [2, 0, 2]}, r"backbone.layer_strides\[1\] must be an integer >= 1, got 0"),
    ({"backbone_upsample_strides": [1, 2, 2]}, r"backbone.upsample_strides \(1, 2, 2\) must bring every block"),
])
def test_a_preset_value_of_the_wrong_type_or_range_is_named(tmp_path, changes, message):
    path = write_preset(tmp_path, **changes)
    with pytest.raises(ValueError, match=f"{re.escape(str(path))}: .*{message}"):
        load_preset(path)


@pytest.mark.parametrize("changes, message", [
    ({"pillar_size": "big"}, r"pillar_size must be a list of 2 numbers"),
    ({"max_cav": 0}, r"max_cav must be an integer >= 1"),
    ({"align_to_world": "False"}, r"align_to_world must be True or False"),
    ({"compression_ratio": 3}, r"compression_ratio 3 must divide"),
    ({"nms_threshold": float("nan")}, r"nms_threshold must be a finite number from 0 to 1"),
    ({"backbone": "deep"}, r"backbone must be a BackboneConfig"),
    ({"anchors": ({"name": "vehicle"},)}, r"anchors must be a list of AnchorClass"),
])
def test_a_keyword_of_the_wrong_type_or_range_is_named(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(load_preset("lite"), **changes)


def test_parts_built_by_keyword_check_their_values():
    with pytest.raises(ValueError, match=r"anchor class 'car' z must be a finite number, got nan"):
        AnchorClass("car", 0, (3.9, 1.6, 1.56), float("nan"))
    with pytest.raises(ValueError, match=r"backbone.layer_nums\[0\] must be an integer >= 0, got -1"):
        BackboneConfig(layer_nums=(-1, 5, 8))


@pytest.mark.parametrize("text, message", [
    (alias_bomb(key="pillar_size"), "the yaml expands .* to more than 1000000 nodes"),
    ("pillar_size: &a [0.4, *a]", "a yaml alias refers to a node that contains it"),
    ("pillar_size: " + "[" * 40 + "]" * 40, "yaml nested deeper than 32 levels"),
    ("pillar_size: [0.4, 0.4\nmax_cav: 5", "unreadable yaml"),
    ("- lite", "expected a mapping at the top level, got list"),
    ("name: !!python/object/apply:os.system ['echo unsafe']", "unreadable yaml"),
], ids=["alias-bomb", "recursive-alias", "deep-nesting", "broken", "not-a-mapping", "python-tag"])
def test_a_preset_yaml_past_the_bounds_is_refused_quickly(tmp_path, text, message, monkeypatch):
    """Refused by a bound, not by running out of time: a graph past the node or depth bound (or one that refers
    to itself) is refused before any Python object is built from it, so an alias bomb is never expanded."""
    import perception.utils.io

    path = tmp_path / "hostile.yaml"
    path.write_text(text)
    assert len(text) < 2048
    loader = perception.utils.io._SAFE_LOADER
    built = []
    construct = loader.construct_document
    monkeypatch.setattr(loader, "construct_document", lambda self, node: built.append(node) or construct(self, node))
    with pytest.raises(ValueError, match=f"{re.escape(str(path))}: {message}"):
        load_preset(path)
    if "nodes" in message or "levels" in message or "alias" in message:
        assert built == []  # the node graph's check refused it: nothing was constructed


def test_an_oversized_preset_file_is_refused_before_it_is_parsed(tmp_path, monkeypatch):
    import perception.utils.io

    monkeypatch.setattr(perception.utils.io, "MAX_YAML_BYTES", 100)
    path = write_preset(tmp_path)
    with pytest.raises(ValueError, match=f"{re.escape(str(path))}: a yaml file of \\d+ bytes, more than the 100"):
        load_preset(path)


def test_every_yaml_read_goes_through_the_bounded_reader():
    """Outside perception/utils/io.py no package module parses YAML itself (benchmarks time the bare loader on
    purpose)."""
    readers = re.compile(r"yaml\.(safe_load|load|full_load|unsafe_load|compose)\b|SafeLoader\(")
    offenders = [str(path.relative_to(ROOT)) for package in ("perception", "coopenv", "policies", "examples")
                 for path in (ROOT / package).rglob("*.py")
                 if path != ROOT / "perception" / "io.py" and readers.search(path.read_text())]
    assert offenders == []


def test_the_config_loads_without_torch():
    code = "import sys, perception.models.config; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0


def _lite_with(**changes):
    """The lite preset's mapping with top-level ``changes``; ``backbone`` and ``anchors`` changes merge into it."""
    data = load_preset("lite").to_dict()
    for key, value in changes.items():
        data[key] = {**data[key], **value} if key == "backbone" else value
    return data


@pytest.mark.parametrize("changes, field", [
    ({"pfn_channels": 2**21}, "pfn_channels"),
    ({"shrink_channels": 2**20}, "shrink_channels"),
    ({"max_points_per_pillar": 2**20}, "max_points_per_pillar"),
    ({"max_pillars_train": 2**30}, "max_pillars_train"),
    ({"max_pillars_test": 2**30}, "max_pillars_test"),
    ({"max_cav": 10**6}, "max_cav"),
    ({"nms_top_k": 10**9}, "nms_top_k"),
    ({"max_detections": 10**9}, "max_detections"),
    ({"backbone": {"num_filters": [32, 64, 2**20]}}, r"backbone.num_filters\[2\]"),
    ({"backbone": {"num_upsample_filters": [48, 48, 2**20]}}, r"backbone.num_upsample_filters\[2\]"),
    ({"backbone": {"layer_nums": [1, 2, 10**6]}}, r"backbone.layer_nums\[2\]"),
    ({"backbone": {"layer_nums": [64] * 3, "num_filters": [2048] * 3}}, "backbone: .* weights"),
    ({"pfn_channels": 2048, "backbone": {"num_filters": [2048, 64, 96]}}, "pfn_channels, backbone, .* weights"),
    ({"backbone": {k: [1] * 100 for k in ("layer_nums", "layer_strides", "num_filters", "upsample_strides",
                                          "num_upsample_filters")}}, "backbone.layer_nums: at most"),
    ({"anchors": [{"name": "car", "label": 0, "size": [4, 2, 1.5], "z": -1.0, "yaws": [0.0] * 100_000}]}, "yaws"),
    ({"anchors": [{"name": f"c{k}", "label": k, "size": [4, 2, 1.5], "z": -1.0} for k in range(1000)]}, "anchors"),
], ids=lambda value: value if isinstance(value, str) else None)
def test_every_size_a_checkpoint_can_set_is_bounded_before_anything_is_built(changes, field):
    with pytest.raises(ValueError, match=field):
        DetectorConfig.from_dict(_lite_with(**changes))


def test_the_shipped_presets_are_within_the_size_bounds():
    for name in ("lite", "paper-opv2v", "paper-codd"):
        load_preset(name)
