"""nuScenes raw-table loader against a hand-built dataroot with hand-computed waypoints."""

import json
import math
import sys

import numpy as np
import pytest
from PIL import Image

from recipe.fire_vla.data.nuscenes import load_nuscenes, main, quaternion_to_rotation, scene_lists
from recipe.fire_vla.data.records import load_records, write_records
from recipe.fire_vla.data.splits import SplitManifest

VERSION = "v1.0-test"
US = 500_000  # 0.5 s between key frames, in microseconds


def _yaw_quaternion(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]  # w, x, y, z


def _left_turn(k):
    # Circle of radius 10 m around (0, 10), starting at the origin heading +x, 15 deg per key frame.
    theta = math.radians(15 * k)
    return (10 * math.sin(theta), 10 - 10 * math.cos(theta), 0.5), theta


def _north(k):
    # Heading 90 deg (world +y) from (10, 5), 2 m per key frame = 4 m/s.
    return (10.0, 5.0 + 2.0 * k, 0.0), math.pi / 2


def _east(k):
    return (100.0 + 3.0 * k, -20.0, 0.0), 0.0


def build_dataroot(root):
    """Three scenes (names sorted != insertion order), CAM_FRONT + CAM_BACK key frames, CAM_FRONT
    sweeps between key frames, and ego poses that differ per channel so a wrong join is visible."""
    tables = {name: [] for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")}
    tables["sensor"] = [
        {"token": "sen-front", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "sen-back", "channel": "CAM_BACK", "modality": "camera"},
    ]
    tables["calibrated_sensor"] = [
        {"token": "cal-front", "sensor_token": "sen-front"},
        {"token": "cal-back", "sensor_token": "sen-back"},
    ]
    tables["log"] = [{"token": "log-1", "location": "boston-seaport"}]
    (root / "samples" / "CAM_FRONT").mkdir(parents=True)
    for name, frames, path in (("scene-0003", 8, _east), ("scene-0002", 8, _left_turn), ("scene-0001", 9, _north)):
        tokens = [f"{name}-s{k}" for k in range(frames)]
        tables["scene"].append(
            {
                "token": f"tok-{name}",
                "name": name,
                "log_token": "log-1",
                "first_sample_token": tokens[0],
                "last_sample_token": tokens[-1],
                "nbr_samples": frames,
            }
        )
        for k, token in enumerate(tokens):
            ts = 1_000_000 + k * US
            tables["sample"].append(
                {
                    "token": token,
                    "timestamp": ts,
                    "scene_token": f"tok-{name}",
                    "prev": tokens[k - 1] if k else "",
                    "next": tokens[k + 1] if k + 1 < frames else "",
                }
            )
            (x, y, z), yaw = path(k)
            tables["ego_pose"].append(
                {"token": f"pose-{token}", "timestamp": ts, "translation": [x, y, z], "rotation": _yaw_quaternion(yaw)}
            )
            filename = f"samples/CAM_FRONT/{token}.jpg"
            Image.new("RGB", (16, 16), (k * 20, 50, 90)).save(root / filename, format="JPEG")
            tables["sample_data"].append(
                {
                    "token": f"sd-{token}",
                    "sample_token": token,
                    "ego_pose_token": f"pose-{token}",
                    "calibrated_sensor_token": "cal-front",
                    "timestamp": ts,
                    "is_key_frame": True,
                    "filename": filename,
                    "fileformat": "jpg",
                    "prev": "",
                    "next": "",
                }
            )
            # Distractors: a CAM_BACK key frame and a CAM_FRONT sweep, both on far-away poses.
            for kind, calib, key in (("back", "cal-back", True), ("sweep", "cal-front", False)):
                tables["ego_pose"].append(
                    {
                        "token": f"pose-{kind}-{token}",
                        "timestamp": ts + 1000,
                        "translation": [999.0, 999.0, 0.0],
                        "rotation": _yaw_quaternion(1.0),
                    }
                )
                tables["sample_data"].append(
                    {
                        "token": f"sd-{kind}-{token}",
                        "sample_token": token,
                        "ego_pose_token": f"pose-{kind}-{token}",
                        "calibrated_sensor_token": calib,
                        "timestamp": ts + 1000,
                        "is_key_frame": key,
                        "filename": f"sweeps/{kind}/{token}.jpg",
                        "fileformat": "jpg",
                        "prev": "",
                        "next": "",
                    }
                )
    (root / VERSION).mkdir()
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows))
    return root


@pytest.fixture()
def dataroot(tmp_path):
    return build_dataroot(tmp_path / "nuscenes")


def test_quaternion_rotation_hand_cases():
    np.testing.assert_allclose(quaternion_to_rotation([1, 0, 0, 0]), np.eye(3))
    # 90 deg about z: x -> y, y -> -x.
    np.testing.assert_allclose(
        quaternion_to_rotation(_yaw_quaternion(math.pi / 2)), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
    )


def test_report_counts_and_order(dataroot):
    records, report = load_nuscenes(str(dataroot), VERSION)
    # Key frames 8 + 8 + 9; a sample needs 6 later key frames: 2 + 2 + 3 kept, 6 dropped per scene.
    assert report["key_frames"] == 25 and report["samples"] == 7 and report["dropped_short_future"] == 18
    assert report["dropped_no_camera"] == 0 and report["scenes"] == 3
    assert [r.sample_id for r in records] == [
        "scene-0001-s0",
        "scene-0001-s1",
        "scene-0001-s2",
        "scene-0002-s0",
        "scene-0002-s1",
        "scene-0003-s0",
        "scene-0003-s1",
    ]
    assert records[0].scene_id == "scene-0001" and records[0].meta["location"] == "boston-seaport"
    assert records[0].image.endswith("samples/CAM_FRONT/scene-0001-s0.jpg")


def test_heading_90_deg_straight_drive(dataroot):
    records, _ = load_nuscenes(str(dataroot), VERSION)
    third = records[2]  # at (10, 9) heading 90 deg; history from (10, 5) and (10, 7)
    # World (10, 11) is 2 m along the heading: ego frame (2, 0); then 4, 6, ..., 12 m.
    np.testing.assert_allclose(third.future, [[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [12, 0]], atol=1e-9)
    assert [h["t"] for h in third.history] == [-1.0, -0.5, 0.0]
    np.testing.assert_allclose([[h["x"], h["y"]] for h in third.history], [[-4, 0], [-2, 0], [0, 0]], atol=1e-9)
    assert "v" not in third.history[0]  # the scene's first key frame has no predecessor
    assert third.history[1]["v"] == pytest.approx(4.0) and "a" not in third.history[1]
    assert third.current["v"] == pytest.approx(4.0) and third.current["a"] == pytest.approx(0.0, abs=1e-9)
    assert third.current["yaw_rate"] == pytest.approx(0.0, abs=1e-12)
    assert records[0].history == [{"t": 0.0, "x": 0.0, "y": 0.0}]


def test_left_turn_from_a_rotated_pose(dataroot):
    records, _ = load_nuscenes(str(dataroot), VERSION)
    first, second = records[3], records[4]
    # On a circle of radius 10, a point theta further along sits at (10 sin theta, 10 - 10 cos theta)
    # in the ego frame, for 15, 30, ..., 90 deg. The second sample starts at heading 15 deg, so the
    # same numbers check the rotation: (2.5882, 0.3407), (5, 1.3397), (7.0711, 2.9289), (8.6603, 5),
    # (9.6593, 7.4118), (10, 10).
    expected = [
        [2.588190, 0.340742],
        [5.0, 1.339746],
        [7.071068, 2.928932],
        [8.660254, 5.0],
        [9.659258, 7.411810],
        [10.0, 10.0],
    ]
    np.testing.assert_allclose(first.future, expected, atol=1e-6)
    np.testing.assert_allclose(second.future, expected, atol=1e-6)
    # The previous key frame is 15 deg back: (10 sin(-15), 10 - 10 cos(-15)) = (-2.5882, 0.3407).
    assert (second.history[0]["x"], second.history[0]["y"]) == pytest.approx((-2.588190, 0.340742), abs=1e-6)
    # Chord 2 * 10 * sin(7.5 deg) = 2.6105 m per 0.5 s; 15 deg per 0.5 s = 0.5236 rad/s.
    assert second.current["v"] == pytest.approx(5.221047, abs=1e-6)
    assert second.current["yaw_rate"] == pytest.approx(math.radians(15) / 0.5, abs=1e-9)


def test_missing_image_is_dropped_and_counted(dataroot):
    (dataroot / "samples" / "CAM_FRONT" / "scene-0002-s1.jpg").unlink()
    records, report = load_nuscenes(str(dataroot), VERSION)
    assert report["dropped_missing_image"] == 1 and report["samples"] == 6
    assert "scene-0002-s1" not in {r.sample_id for r in records}


def test_records_round_trip_relative_to_dataroot(dataroot, tmp_path):
    records, _ = load_nuscenes(str(dataroot), VERSION)
    jsonl = tmp_path / "out" / "records.jsonl"
    write_records(records, str(jsonl), root=str(dataroot))
    assert json.loads(jsonl.read_text().splitlines()[0])["image"] == "samples/CAM_FRONT/scene-0001-s0.jpg"
    loaded = load_records(str(jsonl), root=str(dataroot))
    np.testing.assert_allclose(loaded[4].future, records[4].future, atol=1e-6)


def test_scene_lists_file_and_missing_devkit(tmp_path, monkeypatch):
    path = tmp_path / "lists.json"
    path.write_text(json.dumps({"train": ["scene-0002", "scene-0003"], "val": ["scene-0001"]}))
    assert scene_lists(str(path)) == {"train": ["scene-0002", "scene-0003"], "val": ["scene-0001"]}
    path.write_text(json.dumps(["scene-0001"]))
    with pytest.raises(ValueError, match="maps split names to lists"):
        scene_lists(str(path))
    monkeypatch.setitem(sys.modules, "nuscenes", None)  # import fails as when the devkit is absent
    with pytest.raises(ValueError, match="install nuscenes-devkit"):
        scene_lists()


def test_cli_splits_by_scene_lists(dataroot, tmp_path, capsys):
    lists = tmp_path / "lists.json"
    lists.write_text(json.dumps({"train": ["scene-0002", "scene-0003"], "val": ["scene-0001", "scene-0999"]}))
    out = tmp_path / "converted"
    main(
        [
            f"data.image_root={dataroot}",
            f"data.nuscenes.version={VERSION}",
            f"data.root={out}",
            f"data.nuscenes.scene_lists={lists}",
            "data.calib_scenes=1",
            "data.calib_samples=1",
            "data.rl_prompts=2",
            "rounds=2",
        ]
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["source_report"]["dropped_short_future"] == 18
    with pytest.raises(ValueError, match=r"data.root: required \(data.image_root=DATAROOT"):
        main([f"data.image_root={dataroot}"])
    assert summary["source_report"]["eval_scenes_not_in_records"] == 1
    manifest = SplitManifest.load(str(out / "splits.json"))
    assert manifest.scenes("evaluation") == ["scene-0001"]
    assert len(manifest.samples("evaluation")) == 3 and len(manifest.samples("rl_prompts")) == 2
    assert len(load_records(str(out / "records.jsonl"), root=str(dataroot))) == 7


# --- broken tables: one error naming table, row token and field; no partial output ---------


def _edit_table(dataroot, table, token, edit):
    path = dataroot / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    edit(next(r for r in rows if r.get("token") == token))
    path.write_text(json.dumps(rows))


@pytest.mark.parametrize(
    "table, token, field",
    [
        ("scene", "tok-scene-0002", "first_sample_token"),
        ("scene", "tok-scene-0003", "name"),
        ("sample", "scene-0003-s1", "next"),
        ("sample_data", "sd-scene-0002-s3", "ego_pose_token"),
        ("sample_data", "sd-scene-0001-s0", "timestamp"),
        ("sample_data", "sd-scene-0001-s2", "filename"),
        ("sample_data", "sd-back-scene-0001-s4", "calibrated_sensor_token"),
        ("ego_pose", "pose-scene-0001-s2", "rotation"),
        ("ego_pose", "pose-scene-0003-s7", "translation"),
        ("calibrated_sensor", "cal-front", "sensor_token"),
        ("sensor", "sen-front", "channel"),
    ],
)
def test_missing_field_names_table_row_and_field(dataroot, table, token, field):
    _edit_table(dataroot, table, token, lambda row: row.pop(field))
    with pytest.raises(ValueError, match=f"{table}.json: row '{token}': field '{field}' is missing"):
        load_nuscenes(str(dataroot), VERSION)


@pytest.mark.parametrize(
    "table, token, field, target",
    [
        ("scene", "tok-scene-0002", "first_sample_token", "sample"),
        ("scene", "tok-scene-0001", "log_token", "log"),
        ("sample", "scene-0001-s3", "next", "sample"),
        ("sample_data", "sd-scene-0002-s3", "ego_pose_token", "ego_pose"),
        ("sample_data", "sd-scene-0002-s3", "sample_token", "sample"),
        ("sample_data", "sd-sweep-scene-0003-s0", "calibrated_sensor_token", "calibrated_sensor"),
        ("calibrated_sensor", "cal-back", "sensor_token", "sensor"),
    ],
)
def test_dangling_token_names_table_row_and_field(dataroot, table, token, field, target):
    _edit_table(dataroot, table, token, lambda row: row.update({field: "nope"}))
    with pytest.raises(
        ValueError, match=f"{table}.json: row '{token}': field '{field}' = 'nope' names no row of {target}.json"
    ):
        load_nuscenes(str(dataroot), VERSION)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("rotation", [1.0, 0.0, 0.0], "field 'rotation' must be 4 finite numbers"),
        ("translation", [0.0, "north", 0.0], "field 'translation' must be 3 finite numbers"),
        ("translation", [float("nan"), 0.0, 0.0], "field 'translation' must be 3 finite numbers"),
    ],
)
def test_bad_pose_value_names_row_and_field(dataroot, field, value, message):
    _edit_table(dataroot, "ego_pose", "pose-scene-0002-s5", lambda row: row.update({field: value}))
    with pytest.raises(ValueError, match=f"ego_pose.json: row 'pose-scene-0002-s5': {message}"):
        load_nuscenes(str(dataroot), VERSION)


def test_truncated_or_malformed_table_names_the_file(dataroot):
    path = dataroot / VERSION / "sample_data.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"sample_data\.json: invalid JSON \(.*line 1 column \d+"):
        load_nuscenes(str(dataroot), VERSION)
    path.write_text(json.dumps({"token": "x"}))
    with pytest.raises(ValueError, match=r"sample_data\.json: expected a JSON list of rows"):
        load_nuscenes(str(dataroot), VERSION)
    path.write_text(json.dumps([{"token": "x"}, {"sample_token": "y"}]))
    with pytest.raises(ValueError, match=r"sample_data\.json: row 2: field 'token' is missing"):
        load_nuscenes(str(dataroot), VERSION)


def test_failed_conversion_leaves_no_partial_output(dataroot, tmp_path):
    lists = tmp_path / "lists.json"
    lists.write_text(json.dumps({"train": ["scene-0002", "scene-0003"], "val": ["scene-0001"]}))
    out = tmp_path / "converted"
    out.mkdir()
    (out / "records.jsonl").write_text("an earlier conversion\n")
    # 200 RL prompts cannot come from 4 training samples: the splits fail after the records are built
    with pytest.raises(ValueError, match="RL prompts"):
        main(
            [
                f"data.image_root={dataroot}",
                f"data.nuscenes.version={VERSION}",
                f"data.root={out}",
                f"data.nuscenes.scene_lists={lists}",
                "data.calib_scenes=1",
                "data.calib_samples=1",
                "data.rl_prompts=200",
                "rounds=2",
            ]
        )
    assert sorted(p.name for p in out.iterdir()) == ["records.jsonl"]
    assert (out / "records.jsonl").read_text() == "an earlier conversion\n"
