"""RLDS / OXE TFRecord folders: framing, tf.train.Example, round trips and every kind of bad input."""

import logging
import struct

import numpy as np
import pytest

from fixtures.rlds_layout import rlds_episode_data, write_rlds_dataset
from unilact.cli import main
from unilact.data.rlds import RLDSDataset
from unilact.data.sources import detect_format, open_dataset
from unilact.data.tfrecord import encode_example, iter_records, masked_crc, parse_example, read_record, write_tfrecord
from unilact.data.validate import validate_dataset
from unilact.errors import DatasetError

SHARD0 = "fractal20220817_data-train.tfrecord-00000-of-00002"
SHARD1 = "fractal20220817_data-train.tfrecord-00001-of-00002"


def fractal(tmp_path, **kw):
    return write_rlds_dataset(tmp_path / "fractal20220817_data/0.1.0", **kw)


# ---------------------------------------------------------------- tfrecord.py


def test_masked_crc32c():
    import crc32c

    assert crc32c.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    assert masked_crc(b"") == 0xA282EAD8  # crc 0, rotated, plus TFRecord's mask delta
    crc = crc32c.crc32c(b"abc")
    assert masked_crc(b"abc") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_example_wire_format_matches_hand_encoding():
    # Example{features: Features{feature: {"a": Feature{int64_list: Int64List{value: [1] packed}}}}}
    golden = bytes([0x0A, 0x0C, 0x0A, 0x0A, 0x0A, 0x01, ord("a"), 0x12, 0x05, 0x1A, 0x03, 0x0A, 0x01, 0x01])
    assert encode_example({"a": np.array([1])}) == golden
    assert parse_example(golden)["a"].tolist() == [1]
    floats = bytes([0x0A, 0x0F, 0x0A, 0x0D, 0x0A, 0x01, ord("f"), 0x12, 0x08, 0x12, 0x06, 0x0A, 0x04]) + struct.pack(
        "<f", 1.5
    )
    assert encode_example({"f": np.array([1.5], np.float32)}) == floats
    strings = bytes([0x0A, 0x0D, 0x0A, 0x0B, 0x0A, 0x01, ord("b"), 0x12, 0x06, 0x0A, 0x04, 0x0A, 0x02]) + b"hi"
    assert encode_example({"b": [b"hi"]}) == strings and parse_example(strings)["b"] == [b"hi"]


def test_tfrecord_round_trip(tmp_path):
    path = tmp_path / "x.tfrecord"
    examples = [
        {
            "img": [b"\x00\x01", b"\x02"],
            "f": np.arange(6, dtype=np.float32).reshape(2, 3),
            "b": np.array([True, False]),
        },
        {"s": "text", "i": np.array([-3, 2**40])},
    ]
    assert write_tfrecord(path, examples + [b"raw bytes"]) == 3
    records = list(iter_records(path))
    assert [r[0] for r in records] == [0, 1, 2]
    assert records[1][1] == 12 + len(records[0][2]) + 4  # offsets step over header, data and footer CRC
    assert records[2][2] == b"raw bytes"
    first = parse_example(records[0][2])
    assert first.keys() == ["b", "f", "img"] and first.kind("f") == "float_list" and first.size("f") == 6
    assert first["img"] == [b"\x00\x01", b"\x02"]
    np.testing.assert_array_equal(first["f"], np.arange(6, dtype=np.float32))
    assert first["b"].tolist() == [1, 0]
    second = parse_example(read_record(path, records[1][1], 1)).to_dict()
    assert second["s"] == [b"text"] and second["i"].tolist() == [-3, 2**40]


def test_tfrecord_errors_name_file_record_and_offset(tmp_path):
    path = tmp_path / "x.tfrecord"
    write_tfrecord(path, [{"a": np.arange(50)}, {"a": np.arange(50)}])
    raw = bytearray(path.read_bytes())
    second = len(raw) // 2
    path.write_bytes(raw[:-7])
    with pytest.raises(DatasetError, match=rf"x.tfrecord: record 1 at byte {second}: truncated"):
        list(iter_records(path))
    errors = []
    assert len(list(iter_records(path, errors))) == 1 and "truncated" in errors[0]
    raw[20] ^= 0xFF  # inside record 0's data
    path.write_bytes(raw)
    errors = []
    assert [r[0] for r in iter_records(path, errors)] == [1]  # framing intact: record 1 still read
    assert errors == [f"{path}: record 0 at byte 0: data CRC mismatch ({second - 16} bytes)"]
    raw[20] ^= 0xFF
    raw[second + 2] ^= 0x01  # record 1's length field
    path.write_bytes(raw)
    with pytest.raises(DatasetError, match=rf"record 1 at byte {second}: length CRC mismatch"):
        list(iter_records(path))
    with pytest.raises(DatasetError, match="record 0: not a tf.train.Example"):
        parse_example(b'{"not": "an example"}', "record 0")


# ---------------------------------------------------------------- RLDSDataset


@pytest.mark.parametrize("image_format", ["png", "jpeg"])
def test_round_trip_across_shards(tmp_path, image_format):
    root = fractal(tmp_path, image_format=image_format)
    truth = rlds_episode_data()
    ds = RLDSDataset(root)
    assert ds.format == "RLDS" and ds.name == "fractal20220817_data" and ds.version == "0.1.0"
    assert len(ds) == 3 and ds.num_frames == 5 + 8 + 6 and ds.fps == 3.0
    assert [(e["file"], e["record"]) for e in ds.episodes] == [(SHARD0, 0), (SHARD0, 1), (SHARD1, 0)]
    assert ds.check() == []
    for i, (src, ep) in enumerate(zip(truth, ds, strict=True)):
        assert ep.index == i and ep.role == "demo" and ep.task == "fractal20220817_data"
        assert ep.instruction == src["instruction"] == ds.episodes[i]["instruction"]
        np.testing.assert_array_equal(ep.actions, src["actions"])
        assert ep.states is None and ep.depth is None
        assert ep.rgb.shape == src["rgb"].shape and ep.rgb.dtype == np.uint8
        err = np.abs(ep.rgb.astype(int) - src["rgb"]).mean()
        assert err == 0 if image_format == "png" else err < 3
        assert ep.meta["file"].endswith(ds.episodes[i]["file"]) and ep.meta["record"] == ds.episodes[i]["record"]
    assert ds.modalities()["rgb"] == f"steps/observation/image ({image_format.upper()}, 64x64)"


def test_nested_layout_concatenates_in_listed_order(tmp_path):
    root = fractal(tmp_path)
    src = rlds_episode_data()[1]
    ep = RLDSDataset(root).episode(1)
    np.testing.assert_array_equal(ep.actions[:, :3], src["world_vector"])
    np.testing.assert_array_equal(ep.actions[:, 3:6], src["rotation_delta"])
    np.testing.assert_array_equal(ep.actions[:, 6:], src["gripper"])
    keys = ["steps/action/gripper_closedness_action", ("steps/action/world_vector", 3)]
    custom = RLDSDataset(root, action_layout=keys)
    np.testing.assert_array_equal(custom.episode(1).actions, np.concatenate([src["gripper"], src["world_vector"]], 1))
    assert custom.modalities()["action"] == "[4] (custom: gripper_closedness_action+world_vector)"


def test_flat_layout_with_state_and_metadata(tmp_path):
    root = write_rlds_dataset(tmp_path / "bridge_orig/1.0.0", name="bridge_orig", nested_actions=False, steps=(4, 7))
    truth = rlds_episode_data(steps=(4, 7))
    ds = RLDSDataset(root)
    assert ds.layout_name == "bridge_orig" and ds.fps == 5.0 and ds.check() == []
    assert ds.modalities()["state"] == "[7]" and ds.modalities()["action"] == "[7] (bridge_orig: steps/action)"
    for src, ep in zip(truth, ds, strict=True):
        np.testing.assert_array_equal(ep.actions, src["actions"])
        np.testing.assert_array_equal(ep.states, src["state"])
        assert ep.instruction == src["instruction"]


def test_unknown_dataset_falls_back_to_flat_actions_and_default_fps(tmp_path, caplog):
    root = write_rlds_dataset(tmp_path / "my_robot", name="my_robot", nested_actions=False, episodes=2)
    with caplog.at_level(logging.WARNING, logger="unilact.data.rlds"):
        ds = RLDSDataset(root)
    assert ds.fps == 10.0 and "assuming 10 fps" in caplog.text
    assert ds.layout_name == "flat" and ds.episode(0).actions.shape == (5, 7)
    assert RLDSDataset(root, fps=30).fps == 30.0
    with pytest.raises(DatasetError, match="action_layout 'rt2' unknown"):
        RLDSDataset(root, action_layout="rt2")


def test_without_actions_episodes_are_videos(tmp_path):
    def drop_actions(i, feats):
        return {k: v for k, v in feats.items() if not k.startswith("steps/action")}

    root = write_rlds_dataset(tmp_path / "x", name="unlisted", mutate=drop_actions)
    ds = RLDSDataset(root)
    assert [e["role"] for e in ds.episodes] == ["video"] * 3
    ep = ds.episode(0)
    assert ep.actions is None and ep.role == "video" and ds.modalities()["action"] is None


def test_load_rgb_false_instruction_key_and_int_instruction(tmp_path):
    def codes(i, feats):  # language_table stores the instruction as zero-padded UTF-8 byte values
        t = len(feats["steps/is_first"])
        text = np.zeros(512, np.int64)
        text[:9] = list(b"push left")
        del feats["steps/observation/natural_language_instruction"]
        return feats | {"steps/observation/instruction": np.tile(text, (t, 1))}

    root = fractal(tmp_path, mutate=codes)
    ds = RLDSDataset(root)
    assert ds.episodes[0]["instruction"] == "push left"
    ep = ds.episode(2, load_rgb=False)
    assert ep.rgb.shape == (6, 1, 1, 3) and ep.rgb.dtype == np.uint8 and not ep.rgb.any()
    np.testing.assert_array_equal(ep.actions, rlds_episode_data()[2]["actions"])
    assert RLDSDataset(root, instruction_key="steps/reward").episodes[0]["instruction"] == ""  # numbers, not text


def test_depth_png_in_metres(tmp_path):
    root = fractal(tmp_path, depth=True, image_format="png")
    src = rlds_episode_data()[0]
    ep = RLDSDataset(root, depth_key="steps/observation/depth", depth_scale=1000).episode(0)
    assert ep.depth.dtype == np.float32 and ep.depth.shape == (5, 64, 64)
    np.testing.assert_allclose(ep.depth, src["depth_mm"] / 1000, rtol=1e-6)
    raw = RLDSDataset(root, depth_key="steps/observation/depth").episode(0, load_rgb=False)
    np.testing.assert_array_equal(raw.depth, src["depth_mm"].astype(np.float32))
    assert raw.rgb.shape == (5, 64, 64, 3)


def test_open_dataset_validate_and_cli(tmp_path, capsys):
    root = fractal(tmp_path)
    assert detect_format(root) == "rlds"
    ds = open_dataset(root, image_key="steps/observation/image")
    assert isinstance(ds, RLDSDataset) and len(ds) == 3
    summary, problems = validate_dataset(root)
    assert problems == []
    assert summary["format"] == "RLDS" and summary["episodes"] == 3 and summary["frames"] == 19
    assert summary["roles"] == {"demo": 3} and summary["tasks"] == {"fractal20220817_data": 3}
    assert summary["instructions"] == 3 and summary["duration_s"] == round(19 / 3, 1)
    assert main(["validate", str(root)]) == 0
    out = capsys.readouterr().out
    assert "RLDS, 3 episodes, 19 frames (6.3 s at 3 fps), 1 tasks, 3 instructions" in out
    assert "roles: demo 3" in out


# ---------------------------------------------------------------- bad input


def test_truncated_shard(tmp_path, capsys):
    root = fractal(tmp_path)
    shard = root / SHARD0
    raw = shard.read_bytes()
    second = next(off for k, off, _ in iter_records(shard) if k == 1)
    shard.write_bytes(raw[: second + 100])  # cut inside record 1
    ds = RLDSDataset(root)
    assert len(ds) == 2 and [e["file"] for e in ds.episodes] == [SHARD0, SHARD1]
    assert ds.check() == [
        f"{shard}: record 1 at byte {second}: truncated (header says {len(raw) - second - 16} data bytes, 84 present)"
    ]
    assert main(["validate", str(root)]) == 1
    assert f"record 1 at byte {second}: truncated" in capsys.readouterr().out


def test_flipped_byte_is_a_crc_mismatch(tmp_path):
    root = fractal(tmp_path)
    shard = root / SHARD1
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0x20
    shard.write_bytes(raw)
    ds = RLDSDataset(root)
    assert len(ds) == 2
    assert ds.check() == [f"{shard}: record 0 at byte 0: data CRC mismatch ({len(raw) - 16} bytes)"]
    # a record that goes bad after opening is caught when its episode is read
    good = RLDSDataset(fractal(tmp_path / "b"))
    path = good.root / SHARD0
    raw = bytearray(path.read_bytes())
    raw[-30] ^= 0x01
    path.write_bytes(raw)
    with pytest.raises(DatasetError, match=rf"{SHARD0}: record 1 at byte \d+: data CRC mismatch"):
        good.episode(1)


def test_record_that_is_not_an_example(tmp_path):
    root = fractal(tmp_path, mutate=lambda i, f: b'{"not": "an example"}' if i == 1 else f)
    ds = RLDSDataset(root)
    assert len(ds) == 2
    (problem,) = ds.check()
    assert problem.startswith(f"{root / SHARD0}: record 1: not a tf.train.Example")
    empty = fractal(tmp_path / "b", mutate=lambda i, f: encode_example({"foo": [b"x"]}) if i == 2 else f)
    assert RLDSDataset(empty).check() == [
        f"{empty / SHARD1}: record 0: field steps/is_first missing (0 steps/* features): not an RLDS episode"
    ]


def test_missing_image_key(tmp_path):
    root = fractal(tmp_path)
    with pytest.raises(DatasetError, match=r"image_key='steps/observation/wrist' not found; available: steps/obs"):
        RLDSDataset(root, image_key="steps/observation/wrist")

    def rename(i, feats):
        feats["steps/observation/cam_high"] = feats.pop("steps/observation/image")
        return feats

    renamed = write_rlds_dataset(tmp_path / "b", mutate=rename)
    (renamed / "features.json").unlink()  # so the keys come from the records themselves
    with pytest.raises(DatasetError, match=r"record 0: no image feature among .*available: steps/observation/cam_high"):
        RLDSDataset(renamed)
    assert len(RLDSDataset(renamed, image_key="steps/observation/cam_high")) == 3


def test_step_problems_are_all_listed(tmp_path, capsys):
    def damage(i, feats):
        if i == 0:  # one world_vector row short, image of episode 0 gone
            feats["steps/action/world_vector"] = feats["steps/action/world_vector"][:-1]
            del feats["steps/observation/image"]
        if i == 1:  # flags wrong at both ends
            feats["steps/is_first"] = np.zeros(8, np.int64)
            feats["steps/is_last"] = np.eye(8, dtype=np.int64)[3]
        if i == 2:  # no steps at all
            feats = {k: (v[:0] if isinstance(v, np.ndarray) else []) for k, v in feats.items()}
        return feats

    root = fractal(tmp_path, mutate=damage)
    ds = RLDSDataset(root)
    where = [
        f"{root / SHARD0}: record 0 (episode 0)",
        f"{root / SHARD0}: record 1 (episode 1)",
        f"{root / SHARD1}: record 0 (episode 2)",
    ]
    assert ds.check() == [
        f"{where[0]}: field steps/observation/image missing",
        f"{where[0]}: field steps/action/world_vector has 12 values, expected 5 steps x 3 (steps/is_first)",
        f"{where[1]}: field steps/is_first is not set on step 0",
        f"{where[1]}: field steps/is_last is not set on the last step (7)",
        f"{where[1]}: field steps/is_last is set on step(s) 3 before the last",
        f"{where[2]}: empty episode (steps/is_first has no values)",
    ]
    with pytest.raises(DatasetError, match=r"episode 0\): field steps/observation/image missing"):
        ds.episode(0)
    summary, problems = validate_dataset(root)
    # episodes 0 and 2 also fail to decode, with check()'s own messages: each is listed once
    assert summary is None and problems == ds.check()
    assert main(["validate", str(root)]) == 1
    out = capsys.readouterr().out
    assert "6 problem(s)" in out and all(w in out for w in where)


def test_unreadable_folders(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset directory"):
        RLDSDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: no \*.tfrecord\* shards"):
        RLDSDataset(tmp_path / "empty")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "x-train.tfrecord-00000-of-00001").write_bytes(struct.pack("<Q", 5) + b"\x00" * 20)
    with pytest.raises(DatasetError, match=r"no readable episode in 1 shard\(s\): .*record 0 at byte 0: length CRC"):
        RLDSDataset(garbage)
