"""``make weights`` end to end, with the quick recipe: the pipeline that made the bundled weights."""

import json

from models.mapper import load_mapper
from models.train.default_weights import Recipe, build_weights
from models.vo import load_vo_checkpoint


def test_quick_recipe_builds_loadable_weights_and_a_manifest(tmp_path):
    manifest_path = build_weights(
        Recipe.quick(), tmp_path / "shared", tmp_path / "work", tmp_path / "out", heldout=False
    )
    manifest = json.loads(manifest_path.read_text())
    vo, meta = load_vo_checkpoint(tmp_path / "out" / "vo.pt")
    mapper = load_mapper(tmp_path / "out" / "mapper.pt")
    assert manifest["vo"]["version"]
    assert manifest["mapper"]["version"] == mapper.metadata["version"]
    assert manifest["recipe"]["train_seeds"] == [101, 102]
    assert set(manifest["data"]["train"]) == {"101", "102"}
    # each drive also rendered under one variant, the next in turn, and the mapper saw them
    assert manifest["data"]["variants"] == {"101": ["101_dusk"], "102": ["102_fog"], "109": ["109_rain"]}
    assert mapper.metadata["training_data"]["variants"] == manifest["data"]["variants"]
    assert mapper.metadata["train_config"]["view"]["prob"] == Recipe.quick().mapper_view_prob > 0
    assert (tmp_path / "work" / "data" / "poses" / "102_fog.txt").is_file()
    assert meta["training_data"]["train_sequences"] == ["101", "102"]
    assert vo.config.channels == (8, 16, 16, 32, 32)
    assert set(manifest["seconds"]) >= {"render training drives", "train VO", "train mapper"}
    # the rendered drives are reused by a second run, not rendered again
    again = build_weights(Recipe.quick(), tmp_path / "shared", tmp_path / "work", tmp_path / "out2", heldout=False)
    assert json.loads(again.read_text())["seconds"]["render training drives"] < 5
    # --reuse-vo keeps the VO weights byte for byte and says so; the mapper is trained again
    vo_bytes = (tmp_path / "out" / "vo.pt").read_bytes()
    reused = json.loads(
        build_weights(
            Recipe.quick(), tmp_path / "shared", tmp_path / "work", tmp_path / "out", heldout=False, reuse_vo=True
        ).read_text()
    )
    assert (tmp_path / "out" / "vo.pt").read_bytes() == vo_bytes
    assert reused["vo"]["source"].startswith("reused")
    assert reused["seconds"]["train VO"] == manifest["seconds"]["train VO"]  # carried over, not re-run
    assert reused["mapper"]["source"] == "trained in this run"
    assert reused["vo"]["version"] == manifest["vo"]["version"]


def test_variant_options_are_the_conditions_a_lane_and_a_rig_of_each_drive():
    import pytest

    from models.errors import ConfigError
    from models.train.default_weights import MAPPER_VARIANTS, drive_variants, variant_options

    assert variant_options("fog", 101) == {"condition": "fog"}
    lanes = [variant_options("lanes", seed)["lateral_offset_m"] for seed in range(101, 121)]
    assert lanes[0] == variant_options("lanes", 101)["lateral_offset_m"]  # drawn from the drive's seed
    assert all(1.5 <= abs(m) <= 3.0 for m in lanes)
    assert all(
        (m > 0) == (seed % 2 == 1) for seed, m in zip(range(101, 121), lanes, strict=True)
    )  # both sides, in turn
    a, b = variant_options("rig", 101), variant_options("rig", 102)
    assert a == variant_options("rig", 101) and a != b  # one rig per drive, drawn from its seed
    for rig in (a, b):
        assert abs(rig["camera_yaw_deg"]) <= 6 and abs(rig["camera_pitch_deg"]) <= 3
        assert 1.3 <= rig["mount_height_m"] <= 2.1 and 70 <= rig["fov_deg"] <= 100
    with pytest.raises(ConfigError, match="unknown mapper variant"):
        variant_options("sunny", 101)
    every = drive_variants(Recipe())
    # four in turn, and another vehicle's camera for every drive (once, where it is its turn)
    assert all(4 <= len(set(v)) == len(v) <= 5 and f"{d}_rig" in v for d, v in every.items())
    assert {name.split("_", 1)[1] for v in every.values() for name in v} == set(MAPPER_VARIANTS)
    assert sum(len(v) == 4 for v in every.values()) == 3  # the drives whose turn holds the rig
    with pytest.raises(ConfigError, match="unknown mapper variants"):
        drive_variants(Recipe(every_drive_variants=("sunny",)))
