"""The annotator's small LeRobot v3 reader (w2vla_core.cot.lerobot_io): meta, frames, lazy images."""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from w2vla_core.cot import synthetic
from w2vla_core.cot.lerobot_io import LeRobotDataset, encode_data_url

EPS = [synthetic.pick_place(0), synthetic.pick_place(1, release=False)]


def _red(data: bytes) -> int:
    return int(np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))[0, 0, 0])


def test_reads_meta_frames_and_embedded_images(tmp_path: Path) -> None:
    root = synthetic.write_lerobot_dataset(tmp_path / "ds", EPS, cameras=("main",), fps=10)
    # rows stored out of order and the tasks table in pandas' layout (task string as the index column)
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.take(np.random.default_rng(0).permutation(table.num_rows)), path)
    pq.write_table(
        pa.table({"task_index": [0, 1], "__index_level_0__": [EPS[0].instruction, "unused"]}),
        root / "meta" / "tasks.parquet",
    )
    ds = LeRobotDataset(root)
    assert ds.meta.fps == 10.0 and ds.meta.views == ("main",) and ds.meta.video_keys == ()
    assert ds.episode_indices == (0, 1)
    ep = ds.episode(1)
    assert ep.frame_index.tolist() == list(range(len(EPS[1].state)))
    np.testing.assert_allclose(ep.state, EPS[1].state, atol=1e-6)
    np.testing.assert_allclose(ep.action, EPS[1].action, atol=1e-6)
    assert ep.instruction == EPS[1].instruction
    src = ds.image_source(ep)
    assert _red(src.get("main", 7)) == 7
    assert src.get("wrist", 0) is None
    url = encode_data_url(src.get("main", 3))
    assert url.startswith("data:image/png;base64,")
    assert _red(base64.b64decode(url.split(",", 1)[1])) == 3
    with pytest.raises(KeyError, match="episode 5"):
        ds.episode(5)


def test_decodes_video_frames(tmp_path: Path) -> None:
    av = pytest.importorskip("av")
    fps = 20
    root = synthetic.write_lerobot_dataset(tmp_path / "vid", EPS, fps=fps)
    key = "observation.images.main"
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"][key] = {"dtype": "video", "shape": [16, 16, 3], "names": ["height", "width", "channels"]}
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    video = root / "videos" / key / "chunk-000" / "file-000.mp4"
    video.parent.mkdir(parents=True)
    total = sum(len(e.state) for e in EPS)
    with av.open(str(video), "w") as container:  # both episodes concatenated in one file, as v3 does
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width = stream.height = 16
        stream.pix_fmt = "yuv420p"
        for g in range(total):
            rgb = np.zeros((16, 16, 3), np.uint8)
            rgb[..., 0] = (g * 7) % 256
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    episodes = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    offset = 0
    for row in episodes:
        row[f"videos/{key}/chunk_index"] = 0
        row[f"videos/{key}/file_index"] = 0
        row[f"videos/{key}/from_timestamp"] = offset / fps
        row[f"videos/{key}/to_timestamp"] = (offset + row["length"]) / fps
        offset += row["length"]
    pq.write_table(pa.Table.from_pylist(episodes), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")

    ds = LeRobotDataset(root)
    assert ds.meta.video_keys == (key,)
    ep = ds.episode(1)
    frame = ds.image_source(ep).get("main", 10)
    assert frame is not None
    assert abs(_red(frame) - ((len(EPS[0].state) + 10) * 7) % 256) <= 3  # neighbours differ by 7
