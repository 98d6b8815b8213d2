"""ScanNet's segs.json files: round trip, ScanNet's keys, and errors that name the file."""

import json

import pytest
import torch

from ovmap.data.segs import SEGS_JSON_DEFAULT_PARAMS, read_segs_json, write_segs_json
from ovmap.errors import InputError


def test_segs_json_round_trip_and_scannet_keys(tmp_path):
    seg = torch.tensor([5, 5, 0, 7, 0])
    path = tmp_path / "sub" / "scene0000_00_vh_clean_2.0.050000.segs.json"
    write_segs_json(path, seg, "scene0000_00", 0.05, 20)
    data = json.loads(path.read_text())
    assert list(data) == ["params", "sceneId", "segIndices"]
    assert list(data["params"]) == list(SEGS_JSON_DEFAULT_PARAMS)
    assert data["params"]["kThresh"] == "0.05" and data["params"]["segMinVerts"] == "20"
    assert data["params"]["minPoints"] == "750" and data["params"]["maxLength"] == "1"
    assert data["sceneId"] == "scene0000_00" and data["segIndices"] == [5, 5, 0, 7, 0]
    back = read_segs_json(path, num_points=5)
    assert back.dtype == torch.int64 and back.tolist() == seg.tolist()
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind


def test_read_segs_json_accepts_scannet_files_with_numeric_params(tmp_path):
    path = tmp_path / "s.segs.json"
    path.write_text(
        '{"params":{"kThresh":0.01,"segMinVerts":20},"sceneId":"/s","segIndices":[1,1]}'
    )
    assert read_segs_json(path).tolist() == [1, 1]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "no 'segIndices'"),
        ('{"sceneId": "s"}', "no 'segIndices'"),
        ('{"segIndices": []}', "non-empty list"),
        ('{"segIndices": {"a": 1}}', "non-empty list"),
        ('{"segIndices": [1, 2.5]}', "only integers"),
        ('{"segIndices": [1, true]}', "only integers"),
        ('{"segIndices": [1, -3]}', "must be >= 0; found -3"),
        ('{"segIndices": [1, 99999999999999999999999]}', "beyond int64"),
    ],
)
def test_read_segs_json_errors_name_the_file(tmp_path, text, message):
    path = tmp_path / "bad.segs.json"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_segs_json(path)
    assert str(path) in str(info.value)


def test_read_segs_json_missing_and_wrong_length(tmp_path):
    with pytest.raises(InputError, match="not found") as info:
        read_segs_json(tmp_path / "nope.segs.json")
    assert "nope.segs.json" in str(info.value)
    path = tmp_path / "s.segs.json"
    write_segs_json(path, torch.tensor([0, 0, 2]), "s", 0.05, 20)
    with pytest.raises(InputError, match="3 entries but the mesh has 4 vertices"):
        read_segs_json(path, num_points=4)


def test_write_segs_json_rejects_non_integer_ids(tmp_path):
    with pytest.raises(InputError, match="integers"):
        write_segs_json(tmp_path / "s.json", torch.tensor([0.5]), "s", 0.05, 20)
