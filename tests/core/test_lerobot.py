"""LeRobot v3 writer -> reader round trips (image and video mode), layout and field names, clear errors."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from w2vla_core.data.lerobot import LeRobotReader
from w2vla_core.data.lerobot_writer import LeRobotWriter, demo_features, write_demo_dataset

STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


@pytest.fixture(scope="module")
def image_ds(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("lr") / "img", episodes=3, length=[12, 9, 14])


def test_layout_and_field_names(image_ds):
    root = image_ds
    for rel in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        assert (root / rel).is_file(), rel
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 35, 2)
    assert info["fps"] == 10 and info["splits"] == {"train": "0:3"} and info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(info["features"])
    assert info["features"]["observation.images.main"]["dtype"] == "image"
    assert info["features"]["observation.images.main"]["names"] == ["height", "width", "channels"]

    data = pq.read_table(str(root / "data/chunk-000/file-000.parquet"))
    assert data.schema.field("observation.images.main").type == pa.struct(
        [("bytes", pa.binary()), ("path", pa.string())]
    )
    assert data.column("index").to_pylist() == list(range(35))
    eps = pq.read_table(str(root / "meta/episodes/chunk-000/file-000.parquet")).to_pydict()
    assert eps["dataset_from_index"] == [0, 12, 21] and eps["dataset_to_index"] == [12, 21, 35]
    assert eps["length"] == [12, 9, 14] and eps["tasks"][1] == ["push the blue button"]
    assert {"data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "stats/action/q99"} <= set(eps)
    tasks = pq.read_table(str(root / "meta/tasks.parquet"))
    assert tasks.column("task").to_pylist() == ["pick up the red cube", "push the blue button"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas reads it indexed


def test_stats_match_numpy(image_ds):
    stats = json.loads((image_ds / "meta/stats.json").read_text())
    r = LeRobotReader(image_ds)
    for key in ("action", "observation.state"):
        assert set(stats[key]) == STATS
        x = r.column(key).astype(np.float64)
        np.testing.assert_allclose(stats[key]["min"], x.min(0))
        np.testing.assert_allclose(stats[key]["max"], x.max(0))
        np.testing.assert_allclose(stats[key]["mean"], x.mean(0), atol=1e-6)
        np.testing.assert_allclose(stats[key]["std"], x.std(0), atol=1e-6)
        assert stats[key]["count"] == [35]
    img = stats["observation.images.main"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1) and 0 <= np.min(img["min"]) <= np.max(img["max"]) <= 1


def test_reader_round_trip(image_ds):
    r = LeRobotReader(image_ds)
    assert r.num_episodes == 3 and r.num_frames == 35 and r.fps == 10
    assert r.camera_keys == ["observation.images.main", "observation.images.wrist"] and r.video_keys == []
    e = r.episode(1)
    assert (e.start, e.stop, e.last, e.length, e.tasks) == (12, 21, 20, 9, ("push the blue button",))
    assert r.tasks == {0: "pick up the red cube", 1: "push the blue button"}
    imgs = r.frames("observation.images.main", [12, 20, 0])  # (3, H, W, 3), lossless PNG
    assert imgs.shape == (3, 32, 32, 3) and imgs.dtype == np.uint8
    assert imgs[:, 0, 0, 0].tolist() == [(8 * 0 + 40) % 256, (8 * 8 + 40) % 256, 0]
    assert (imgs[:, :, :, 1] == np.array([40, 40, 0])[:, None, None]).all()
    row = r.row(13)
    assert row["frame_index"] == 1 and row["episode_index"] == 1 and row["task"] == "push the blue button"
    np.testing.assert_allclose(row["action"], np.sin(np.pi * 1 / 9 + np.arange(4)) + 0.1, rtol=1e-6)
    assert r.column("timestamp")[13] == pytest.approx(0.1)
    r2 = pickle.loads(pickle.dumps(r))  # DataLoader workers: no tables, caches or containers travel
    assert (
        r2._table is None
        and (r2.frames("observation.images.wrist", [5]) == r.frames("observation.images.wrist", [5])).all()
    )


def test_data_files_roll_over(tmp_path):
    root = write_demo_dataset(tmp_path / "ds", episodes=3, length=6)
    r1 = LeRobotReader(root)
    small = tmp_path / "small"
    w = LeRobotWriter(small, fps=10, features=demo_features(cameras=("main", "wrist")), data_files_size_in_mb=1e-4)
    for e in r1.episodes:
        rows = list(range(e.start, e.stop))
        w.add_episode(
            {k: r1.frames(k, rows) for k in r1.camera_keys}
            | {k: r1.column(k)[e.start : e.stop] for k in ("observation.state", "action")},
            e.tasks[0],
        )
    w.finalize()
    assert len(list((small / "data").glob("chunk-*/file-*.parquet"))) == 3
    r2 = LeRobotReader(small)
    assert [(e.start, e.stop) for e in r2.episodes] == [(e.start, e.stop) for e in r1.episodes]
    np.testing.assert_array_equal(
        r2.frames("observation.images.main", range(18)), r1.frames("observation.images.main", range(18))
    )
    np.testing.assert_array_equal(r2.column("action"), r1.column("action"))


def test_video_mode_round_trip(tmp_path):
    pytest.importorskip("av")
    root = write_demo_dataset(tmp_path / "vid", episodes=2, length=[10, 13], use_videos=True)
    info = json.loads((root / "meta/info.json").read_text())
    feat = info["features"]["observation.images.wrist"]
    assert feat["dtype"] == "video" and feat["info"]["video.codec"] == "av1" and feat["info"]["video.fps"] == 10
    mp4 = root / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    assert mp4.is_file()  # both episodes concatenated in one file
    r = LeRobotReader(root, video_cache_frames=64)
    e1 = r.episode(1)
    assert e1.videos["observation.images.wrist"] == (0, 0, pytest.approx(1.0), pytest.approx(2.3))
    # Sequential clip reads (as the dataset makes them) decode every frame about once.
    for t in range(r.num_frames):
        clip = r.frames("observation.images.wrist", [max(t - 3, 0), max(t - 2, 0), max(t - 1, 0), t])
        expect = (8 * (t - (0 if t < 10 else 10)) + 40 * (t >= 10)) % 256
        assert abs(int(clip[-1, :, :, 0].mean()) - expect) <= 3, t
    assert r._video is not None and r._video.decoded <= r.num_frames + 16
    # A random frame far away still decodes right (seek).
    far = r.frames("observation.images.main", [3])[0]
    assert abs(int(far[:, :, 0].mean()) - 24) <= 3


def test_clear_errors(tmp_path, image_ds):
    with pytest.raises(FileNotFoundError, match="meta/info.json"):
        LeRobotReader(tmp_path / "nothing")
    with pytest.raises(FileExistsError, match="already holds a LeRobot dataset"):
        LeRobotWriter(image_ds, fps=10, features=demo_features())
    w = LeRobotWriter(tmp_path / "new", fps=10, features=demo_features())
    good = {
        "observation.images.main": np.zeros((3, 32, 32, 3), np.uint8),
        "observation.state": np.zeros((3, 4), np.float32),
        "action": np.zeros((3, 4), np.float32),
    }
    with pytest.raises(ValueError, match="missing \\['action'\\]"):
        w.add_episode({k: v for k, v in good.items() if k != "action"}, "task")
    with pytest.raises(ValueError, match="observation.images.main"):
        w.add_episode(good | {"observation.images.main": np.zeros((3, 16, 16, 3), np.uint8)}, "task")
    with pytest.raises(ValueError, match="same number"):
        w.add_episode(good | {"action": np.zeros((2, 4), np.float32)}, "task")
    with pytest.raises(ValueError, match="finite"):
        w.add_episode(good | {"action": np.full((3, 4), np.nan, np.float32)}, "task")
    with pytest.raises(ValueError, match="at least one episode"):
        w.finalize()
    r = LeRobotReader(image_ds)
    with pytest.raises(KeyError, match="cameras are"):
        r.frames("observation.images.top", [0])
    with pytest.raises(KeyError, match="no episode 7"):
        r.episode(7)
    with pytest.raises(IndexError):
        r.frames("observation.images.main", [35])


# ------------------------------------------------------------------------------------------ what the annotator reads
def _synthetic_ds(tmp_path):
    from w2vla_core.cot import synthetic

    eps = [synthetic.pick_place(0), synthetic.pick_place(1, release=False)]
    phases = [p for ep in eps for p in ep.phases]
    root = synthetic.write_lerobot_dataset(
        tmp_path / "cot", eps, cameras=("main",), fps=10, extra_columns={"expert_phase": phases}
    )
    return root, eps, phases


def test_episode_columns_values_tasks_and_encoded_frames(tmp_path):
    import io

    from PIL import Image

    root, eps, phases = _synthetic_ds(tmp_path)
    # the tasks table in pandas' layout (task string as the index column), with a task nothing uses
    pq.write_table(
        pa.table({"task_index": [0, 1], "__index_level_0__": [eps[0].instruction, "unused"]}),
        str(root / "meta" / "tasks.parquet"),
    )
    r = LeRobotReader(root)
    assert r.fps == 10 and r.robot_type == "synthetic" and r.camera_keys == ["observation.images.main"]
    assert {"expert_phase", "observation.state", "observation.images.main"} <= set(r.data_columns)
    assert r.features["expert_phase"]["dtype"] == "string" and "expert_phase" not in r.stats
    assert [e.index for e in r.episodes] == [0, 1]
    e1 = r.episode(1)
    np.testing.assert_array_equal(r.episode_column(1, "observation.state"), eps[1].state)
    np.testing.assert_array_equal(r.episode_column(1, "action"), eps[1].action)
    assert r.episode_column(1, "frame_index").tolist() == list(range(len(eps[1].state)))
    assert r.values("expert_phase") == phases and r.values("expert_phase")[e1.start : e1.stop] == list(eps[1].phases)
    assert r.episode_task(0) == eps[0].instruction
    with pytest.raises(KeyError, match="no column 'nope'"):
        r.values("nope")
    # image mode: the stored PNG exactly as written (the cell's bytes), frame t of an episode is red t
    cell = pq.read_table(str(root / "data/chunk-000/file-000.parquet"), columns=["observation.images.main"])
    png = r.encoded_frame("observation.images.main", e1.start + 7)
    assert png == cell.column(0)[e1.start + 7].as_py()["bytes"]
    assert np.asarray(Image.open(io.BytesIO(png)))[0, 0, 0] == 7
    with pytest.raises(KeyError, match="cameras are"):
        r.encoded_frame("observation.images.wrist", 0)
    with pytest.raises(IndexError):
        r.encoded_frame("observation.images.main", r.num_frames)
    # pickles (as for DataLoader workers) after values were read and frames served
    r2 = pickle.loads(pickle.dumps(r))
    assert r2._values == {} and r2.encoded_frame("observation.images.main", 3) == r.encoded_frame(
        "observation.images.main", 3
    )


def test_episode_task_falls_back_to_meta_episodes(tmp_path):
    root, eps, _ = _synthetic_ds(tmp_path)
    # task_index 1 is not in tasks.parquet: the instruction comes from meta/episodes `tasks`
    pq.write_table(pa.table({"task_index": [0], "task": [eps[0].instruction]}), str(root / "meta" / "tasks.parquet"))
    r = LeRobotReader(root)
    assert r.episode_task(0) == eps[0].instruction and r.episode_task(1) == eps[1].instruction


def test_video_encoded_frames_match_frames_from_threads(tmp_path):
    import io
    from concurrent.futures import ThreadPoolExecutor

    from PIL import Image

    pytest.importorskip("av")
    root = write_demo_dataset(tmp_path / "vid", episodes=2, length=[8, 11], use_videos=True)
    r = LeRobotReader(root)
    key = "observation.images.wrist"
    want = LeRobotReader(root).frames(key, range(r.num_frames))
    jobs = [(key, row) for row in reversed(range(r.num_frames))] + [("observation.images.main", 3)] * 4
    with ThreadPoolExecutor(max_workers=4) as pool:  # one reader shared by threads, as w2vla-annotate does
        got = list(pool.map(lambda job: r.encoded_frame(*job), jobs))
    assert all(g.startswith(b"\x89PNG\r\n\x1a\n") for g in got)
    decoded = [np.asarray(Image.open(io.BytesIO(g)).convert("RGB")) for g in got[: r.num_frames]]
    np.testing.assert_array_equal(np.stack(decoded[::-1]), want)


def test_string_features(tmp_path):
    feats = demo_features(cameras=()) | {"phase": {"dtype": "string", "shape": [1], "names": None}}
    w = LeRobotWriter(tmp_path / "s", fps=5, features=feats)
    frames = {"observation.state": np.zeros((3, 4), np.float32), "action": np.zeros((3, 4), np.float32)}
    with pytest.raises(ValueError, match="sequence of T strings"):
        w.add_episode(frames | {"phase": [1, 2, 3]}, "task")
    w.add_episode(frames | {"phase": ["a", "b", "c"]}, "task")
    w.add_episode(frames | {"phase": ("d", "e", "f")}, "task")
    root = w.finalize()
    data = pq.read_table(str(root / "data/chunk-000/file-000.parquet"))
    assert data.schema.field("phase").type == pa.string()
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["phase"] == {"dtype": "string", "_type": "Value"}
    assert "phase" not in json.loads((root / "meta/stats.json").read_text())
    eps = pq.read_table(str(root / "meta/episodes/chunk-000/file-000.parquet")).column_names
    assert not any(c.startswith("stats/phase/") for c in eps)
    r = LeRobotReader(root)
    assert r.values("phase") == list("abcdef") and r.row(4)["task"] == "task" and "phase" not in r.row(4)
    with pytest.raises(ValueError, match="expected \\[1\\] for a string feature"):
        LeRobotWriter(tmp_path / "bad", fps=5, features={"phase": {"dtype": "string", "shape": [2]}})


_PEAK_SCRIPT = """
import json, sys
import pyarrow as pa
from w2vla_core.data.lerobot import LeRobotReader
r = LeRobotReader(sys.argv[1])
key = r.camera_keys[0]
col = r._image_table().column(key)
pool = pa.default_memory_pool()
before = pool.max_memory()
r.frames(key, [3, r.num_frames - 2])
print(json.dumps({"grew": pool.max_memory() - before, "column": col.nbytes, "chunks": col.num_chunks}))
"""


def test_reading_a_frame_does_not_copy_the_image_column(tmp_path):
    # ChunkedArray.take concatenates every chunk of a column first: each request copied all the images of the
    # dataset (53 MB on 200 pick-place episodes; 20 ms of a ~1 s training step, per camera and sample). Noise
    # images, so PNG keeps them large; one episode per chunk as the writer stores them. Arrow's peak-allocation
    # counter only rises, so it is read in a fresh interpreter.
    import subprocess
    import sys

    rng = np.random.default_rng(0)
    w = LeRobotWriter(tmp_path / "noise", fps=10, features=demo_features(32, 32, cameras=("main",)))
    for _ in range(40):
        w.add_episode(
            {
                "observation.images.main": rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8),
                "observation.state": np.zeros((5, 4), np.float32),
                "action": np.zeros((5, 4), np.float32),
            },
            "pick up the red cube",
        )
    root = w.finalize()
    out = subprocess.run(
        [sys.executable, "-c", _PEAK_SCRIPT, str(root)], capture_output=True, text=True, check=True, timeout=120
    )
    m = json.loads(out.stdout)
    assert m["chunks"] >= 10 and m["column"] > 500_000, m
    assert m["grew"] < m["column"] / 10, m


def test_image_cache_decodes_each_frame_once_per_request(image_ds, monkeypatch):
    # a request with more frames than the cache holds: its own decodes evict frames it returns, which were then
    # decoded a second time; and the frames must still come back in request order
    key = "observation.images.main"
    want = LeRobotReader(image_ds).frames(key, [4, 0, 7, 2, 5])
    r = LeRobotReader(image_ds, image_cache_frames=2)
    decoded = []
    real = LeRobotReader._decode_image_cell
    monkeypatch.setattr(
        LeRobotReader, "_decode_image_cell", lambda self, k, row, cell: decoded.append(row) or real(self, k, row, cell)
    )
    r.frames(key, [0, 7])
    assert sorted(decoded) == [0, 7]
    decoded.clear()
    got = r.frames(key, [4, 0, 7, 2, 5])  # 0 and 7 are cached; three new frames evict them during the call
    assert sorted(decoded) == [2, 4, 5], decoded
    assert (got == want).all()
    assert len(r._image_cache) == 2
