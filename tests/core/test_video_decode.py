"""Video decoding of LeRobot datasets whose decode order differs from display order (HEVC, LeRobot's `vcodec="hevc"`
hardware-encoder codec): every frame is reachable, and one call may want more frames than the cache holds."""

from __future__ import annotations

import numpy as np
import pytest

av = pytest.importorskip("av")

from w2vla_core.data.lerobot import LeRobotReader, VideoFrameCache
from w2vla_core.data.lerobot_writer import LeRobotWriter, demo_features

FPS, T, EPISODES = 10, 20, 2
KEY = "observation.images.main"


def _level(e: int, i: int) -> int:
    return 6 * i + 40 * e  # channel 0 of frame i of episode e (flat frames survive lossy coding within a few levels)


@pytest.fixture(scope="module")
def hevc(tmp_path_factory):
    if "libx265" not in av.codecs_available:
        pytest.skip("this PyAV build has no libx265 encoder")
    root = tmp_path_factory.mktemp("hevc") / "ds"
    w = LeRobotWriter(
        root, fps=FPS, features=demo_features(64, 64, 4, 4, ("main",), True), use_videos=True, video_codec="libx265"
    )
    for e in range(EPISODES):
        img = np.zeros((T, 64, 64, 3), np.uint8)
        img[..., 0] = np.array([_level(e, i) for i in range(T)])[:, None, None]
        img[..., 1] = 128
        zeros = np.zeros((T, 4), np.float32)
        w.add_episode({KEY: img, "observation.state": zeros, "action": zeros}, "pick")
    w.finalize()
    path = next(root.glob("videos/**/*.mp4"))
    with av.open(str(path)) as c:  # the property that broke exact seeking: packets out of display order
        pts = [p.pts for p in c.demux(c.streams.video[0]) if p.pts is not None]
        assert c.streams.video[0].codec_context.name == "hevc"
    assert pts != sorted(pts)
    return root, str(path)


def _check(frames: np.ndarray, numbers: list[int]) -> None:
    want = np.array([_level(n // T, n % T) for n in numbers], float)
    got = frames[..., 0].reshape(len(numbers), -1).mean(1)
    np.testing.assert_allclose(got, want, atol=4)


def test_every_hevc_frame_is_reachable_on_its_own(hevc):
    _, path = hevc
    unreachable = []
    for n in range(EPISODES * T):
        try:
            f = VideoFrameCache(readahead=0).get(path, [n / FPS], FPS, 1e-4)  # a fresh cache: a seek per frame
        except ValueError:
            unreachable.append(n)
            continue
        _check(f, [n])
    assert not unreachable, f"frames {unreachable} could not be decoded"


def test_hevc_dataset_reads_every_row_in_any_order(hevc):
    root, _ = hevc
    r = LeRobotReader(root)
    rows = list(np.random.default_rng(0).permutation(r.num_frames))
    frames = np.stack([r.frames(KEY, [row])[0] for row in rows])
    _check(frames, [r.index_of(int(row)) for row in rows])  # one file: frame number = global index


def test_one_call_may_want_more_frames_than_the_cache_holds(hevc):
    _, path = hevc
    cache = VideoFrameCache(max_frames=8, readahead=4)
    numbers = list(range(EPISODES * T))
    frames = cache.get(path, [n / FPS for n in numbers], FPS, 1e-4)
    assert frames.shape[0] == len(numbers)
    _check(frames, numbers)
    assert len(cache._frames) <= 8  # the cache stays within its bound
    with pytest.raises(ValueError, match="shorter than its episode metadata"):  # a frame past the end is still named
        cache.get(path, [(EPISODES * T + 5) / FPS], FPS, 1e-4)
