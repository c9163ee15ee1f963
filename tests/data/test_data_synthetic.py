"""Synthetic scenes: determinism, geometry of the rendered view, braking, and the image/history gap."""

import json
import os

import numpy as np
import pytest

from recipe.fire_vla.data import baselines
from recipe.fire_vla.data.records import load_records
from recipe.fire_vla.data.render import Camera, RoadView, render_front_view
from recipe.fire_vla.data.splits import SplitManifest
from recipe.fire_vla.data.synthetic import (
    STOP_MARGIN,
    SyntheticConfig,
    generate_scenes,
    main,
    scene_samples,
    write_dataset,
)

SMALL_SPLITS = {"eval_scenes": 1, "calib_scenes": 1, "calib_samples": 4, "rl_prompts": 4, "num_rounds": 2}


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(60, seed=3)


def _files(directory):
    out = {}
    for base, _, names in os.walk(directory):
        for name in names:
            path = os.path.join(base, name)
            with open(path, "rb") as handle:
                out[os.path.relpath(path, directory)] = handle.read()
    return out


def test_same_seed_gives_identical_bytes(tmp_path):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        write_dataset(str(tmp_path / name), 4, seed, SyntheticConfig(), SMALL_SPLITS, split_seed=42)
    a, b, c = (_files(tmp_path / d) for d in "abc")
    assert len([p for p in a if p.endswith(".png")]) == 32  # 4 scenes x 8 samples
    assert a == b  # JSONL, every PNG and the split manifest
    assert a["records.jsonl"] != c["records.jsonl"]


def test_scene_depends_only_on_seed_and_index():
    alone = scene_samples(2, seed=5)
    among = generate_scenes(3, seed=5)[16:24]
    assert [s.sample_id for s in alone] == [s.sample_id for s in among]
    for x, y in zip(alone, among):
        np.testing.assert_array_equal(x.future, y.future)
        assert x.load_image().tobytes() == y.load_image().tobytes()


def test_consecutive_samples_share_one_drive():
    # Sample k+1's state at t=-0.5 s and sample k's waypoint at +0.5 s are the same 0.5 s of motion
    # seen from the two ego frames: a rotation keeps its length.
    samples = scene_samples(0, seed=1)
    for now, nxt in zip(samples, samples[1:]):
        step_ahead = np.hypot(*now.future[0])
        step_back = np.hypot(nxt.history[-2]["x"], nxt.history[-2]["y"])
        assert step_ahead == pytest.approx(step_back, abs=1e-9)
        assert nxt.history[-2]["v"] == now.current["v"] and nxt.history[-2]["a"] == now.current["a"]
    assert all(s.history[-1] == {**s.history[-1], "t": 0.0, "x": 0.0, "y": 0.0} for s in samples)
    assert [h["t"] for h in samples[0].history] == [-1.5, -1.0, -0.5, 0.0]


def _marking_centres(image, row):
    """Mean column of the white pixels left and right of the lane's middle on ``row``."""
    cols = np.flatnonzero((np.asarray(image, dtype=np.int16)[row] > 200).all(axis=1))
    gap = np.argmax(np.diff(cols))  # the widest gap separates the two markings
    return cols[: gap + 1].mean(), cols[gap + 1 :].mean()


def _arc_view(curvature, n=90, step=0.5):
    s = step * np.arange(1, n + 1)
    heading = curvature * s
    if curvature == 0:
        centre = np.stack([s, np.zeros_like(s)], axis=1)
    else:
        centre = np.stack([np.sin(heading) / curvature, (1 - np.cos(heading)) / curvature], axis=1)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return RoadView(centre=centre, normal=normal)


def test_lane_markings_follow_the_road():
    cam = Camera()  # 112 x 112, focal 112 px, horizon row 28, camera 1.5 m up
    # Ground at X = 10 m is on row 28 + 112 * 1.5 / 10 = 44.8 -> row 45 (X = 9.88 m there).
    # Straight road: markings at Y = +-1.75 m -> columns 56 -+ 112 * 1.75 / 9.88 = 36.2 and 75.8.
    left_line, right_line = _marking_centres(render_front_view(_arc_view(0.0), cam), 45)
    assert left_line == pytest.approx(36.2, abs=1.0)
    assert right_line == pytest.approx(75.8, abs=1.0)
    # Left curve, curvature 0.02: at X = 20 m (row 28 + 8.4 = 36.4 -> row 36, X = 21.0 m) the centre
    # is at Y ~ 0.02 * 21^2 / 2 = 4.4 m, i.e. column 56 - 112 * 4.4 / 21 = 32.5 (left of centre).
    assert np.mean(_marking_centres(render_front_view(_arc_view(0.02), cam), 36)) == pytest.approx(32.5, abs=2.0)
    assert np.mean(_marking_centres(render_front_view(_arc_view(-0.02), cam), 36)) == pytest.approx(79.5, abs=2.0)


def test_obstacle_and_stop_line_are_drawn_where_they_stand():
    cam = Camera()
    view = _arc_view(0.0)
    view.obstacle = 39  # centre[39] is 20 m ahead
    rgb = np.asarray(render_front_view(view, cam), dtype=np.int16)
    red = np.argwhere((rgb[..., 0] > 150) & (rgb[..., 1] < 80))
    # Box 1.8 m wide, 1.5 m tall at X = 20 m: columns 56 -+ 112 * 0.9 / 20 = 51 .. 61,
    # rows 28 (top, at camera height) .. 28 + 8.4 = 36.4 (ground).
    assert red[:, 1].min() == pytest.approx(51, abs=1) and red[:, 1].max() == pytest.approx(61, abs=1)
    assert red[:, 0].min() == 28 and red[:, 0].max() == pytest.approx(36, abs=1)
    assert baselines.image_features(render_front_view(view, cam))[-1] == pytest.approx(20.0, rel=0.1)
    view = _arc_view(0.0)
    view.stop_line = 19  # 10 m ahead
    feats = baselines.image_features(render_front_view(view, cam))
    assert feats[-4] == 1.0 and feats[-3] == pytest.approx(10.0, rel=0.1) and feats[-2] == 0.0


def test_a_seen_stop_makes_the_ego_brake(scenes):
    # A pending stop line / obstacle whose stop point D is under 1.1 s away at the current speed v:
    # braking at constant deceleration reaches it at 2 D / v < 2.2 s, and the ego then waits >= 1 s,
    # so one whole 0.5 s future step is spent standing at the stop point.
    checked = 0
    for s in scenes:
        event = s.meta["event"]
        if event is None:
            continue
        to_stop = s.meta["event_distance"] - STOP_MARGIN[event]
        v = s.current["v"]
        if v > 2.0 and 0.0 < to_stop < 1.1 * v:
            checked += 1
            steps = np.hypot(*np.diff(s.future, axis=0).T)
            standing = int(np.argmin(steps))
            assert steps[standing] < 0.01, s.sample_id
            assert np.hypot(*s.future[standing]) == pytest.approx(to_stop, abs=0.3), s.sample_id
    assert checked >= 20


def test_image_features_beat_history_only_on_held_out_scenes(scenes):
    train = [s for s in scenes if s.meta["scene_index"] < 40]
    test = [s for s in scenes if s.meta["scene_index"] >= 40]
    errors = {}
    for use_image in (False, True):
        weights = baselines.fit_planner(train, use_image)
        errors[use_image] = baselines.mean_l2(baselines.predict(weights, test, use_image), test)
    extrapolated = baselines.mean_l2(np.stack([baselines.constant_velocity_yaw_rate(s) for s in test]), test)
    assert errors[True] < 0.85 * errors[False]
    assert errors[False] - errors[True] > 0.1  # metres of Avg L2
    assert extrapolated > errors[False]


def test_constant_velocity_yaw_rate_on_hand_cases():
    sample = scene_samples(0, seed=0)[0]
    sample.history[-1].update(v=4.0, yaw_rate=0.0)
    np.testing.assert_allclose(
        baselines.constant_velocity_yaw_rate(sample), [[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [12, 0]]
    )
    # v = pi m/s, yaw rate pi/6 rad/s: a circle of radius 6 m; at t = 3 s the ego has turned 90 deg.
    sample.history[-1].update(v=np.pi, yaw_rate=np.pi / 6)
    np.testing.assert_allclose(baselines.constant_velocity_yaw_rate(sample)[-1], [6.0, 6.0], atol=1e-12)


def test_cli_writes_a_loadable_dataset(tmp_path, capsys):
    out = tmp_path / "synth"
    summary = main(
        [
            f"data.root={out}",
            "data.num_scenes=6",
            "data.samples_per_scene=8",
            "trainer.seed=1",
            "data.eval_scenes=2",
            "data.calib_scenes=1",
            "data.calib_samples=8",
            "data.rl_prompts=6",
        ]
    )
    assert json.loads(capsys.readouterr().out)["samples"] == 48
    records = load_records(str(out / "records.jsonl"))
    assert len(records) == 48 and records[0].load_image().size == (112, 112)
    manifest = SplitManifest.load(str(out / "splits.json"))
    assert summary["splits"]["rounds"] == [3, 3]
    assert len(manifest.samples("evaluation")) == 16 and len(manifest.samples("sft_train")) == 24
    with pytest.raises(ValueError, match="data.root: expected the directory to write the dataset to"):
        main(["data.num_scenes=6"])


def test_config_and_size_errors():
    with pytest.raises(ValueError, match="num_scenes must be >= 1"):
        generate_scenes(0)
    samples = scene_samples(0, seed=0, cfg=SyntheticConfig(samples_per_scene=2, image_size=56))
    assert len(samples) == 2 and samples[0].load_image().size == (56, 56)
