"""W2VLADataset: boundary padding at both episode ends (history, future, action chunk + mask) exactly as the server's
HistoryRing pads, state padding, CoT annotations, camera maps, normalization, collate -> a Batch the model takes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")

from w2vla_core.config import get_config
from w2vla_core.data.dataset import (
    COT_PATH,
    W2VLADataset,
    collate,
    compute_normalizers,
    infer_camera_map,
    parse_camera_map,
)
from w2vla_core.data.history import HistoryRing
from w2vla_core.data.lerobot import LeRobotReader
from w2vla_core.data.lerobot_writer import write_demo_dataset

CAMS = {"main": "observation.images.main", "wrist": "observation.images.wrist"}
LENGTHS = [12, 9, 14]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("ds") / "img", episodes=3, length=LENGTHS)


@pytest.fixture(scope="module")
def cfg():
    return get_config("tiny")  # views main + wrist, h = 8, stride 1, H_a = 8, A = 4, state_dim = 4


def _frame_ids(clip: torch.Tensor, episode: int) -> list[int]:
    """Frame index encoded in channel 0 of a (3, h, H, W) clip: value = (8 i + 40 e) % 256."""
    v = (clip[0, :, 0, 0] * 255).round().long().tolist()
    return [((x - 40 * episode) % 256) // 8 for x in v]


def test_padding_at_both_episode_ends(root, cfg):
    ds = W2VLADataset(root, cfg, CAMS)
    assert len(ds) == sum(LENGTHS)
    h, ha = cfg.history_len, cfg.action_head.action_horizon
    unnorm = ds.normalizers["action"].unnormalize
    raw = LeRobotReader(root).column("action")
    for ep, (start, n) in enumerate(zip([0, 12, 21], LENGTHS, strict=True)):
        # Episode start: history = the first frame repeated; the future is real.
        s = ds[start]
        assert _frame_ids(s["wrist_history"]["wrist"], ep) == [0] * h
        assert _frame_ids(s["wrist_future"]["wrist"], ep) == [min(k, n - 1) for k in range(1, h + 1)]
        assert s["action_mask"].all()
        s = ds[start + 2]
        assert _frame_ids(s["wrist_history"]["wrist"], ep) == [0] * (h - 2) + [1, 2]
        # Episode end: the future and the action chunk repeat the last frame / action, and the mask says so.
        last = start + n - 1
        s = ds[last]
        assert _frame_ids(s["wrist_future"]["wrist"], ep) == [n - 1] * h
        assert _frame_ids(s["wrist_history"]["wrist"], ep) == [max(n - 1 - k, 0) for k in range(h - 1, -1, -1)]
        assert s["action_mask"].tolist() == [True] + [False] * (ha - 1)
        np.testing.assert_allclose(unnorm(s["actions"].numpy()), np.repeat(raw[last][None], ha, 0), atol=1e-5)
        s = ds[last - 2]
        assert s["action_mask"].tolist() == [True] * 3 + [False] * (ha - 3)
        np.testing.assert_allclose(
            unnorm(s["actions"].numpy()), raw[[last - 2, last - 1] + [last] * (ha - 2)], atol=1e-5
        )
        assert _frame_ids(s["wrist_future"]["wrist"], ep) == [n - 2] + [n - 1] * (h - 1)
        # The current VLM view is frame t (resized 32 -> 64 keeps the constant image).
        cur = ds[start + 5]["images"]["main"]
        assert cur.shape == (3, 64, 64) and _frame_ids(cur[:, None], ep) == [5]


def test_history_matches_the_servers_ring(root, cfg):
    """A session that streams an episode from its start sees exactly the training history clips (stride 2)."""
    cfg2 = dataclasses.replace(cfg, history_stride=2)
    ds = W2VLADataset(root, cfg2, CAMS)
    reader = ds.reader
    ep = reader.episode(2)
    ring = HistoryRing(length=cfg2.history_len, stride=2)
    for step, row in enumerate(range(ep.start, ep.stop)):
        ring.push(reader.frames(CAMS["wrist"], [row])[0], step=step)
        served = torch.from_numpy(ring.clip()).permute(3, 0, 1, 2).float() / 255  # (3, h, H, W)
        np.testing.assert_array_equal(ds[row]["wrist_history"]["wrist"].numpy(), served.numpy())
    # The future target at the last frame: the official RoboTwin (stride 2) window ending at the episode end.
    idx = ds.indices(ep.stop - 1)
    assert idx["future"].tolist() == [max(ep.last - 2 * k, ep.start) for k in range(cfg2.history_len - 1, -1, -1)]
    assert idx["wrist_weight"] == 0.0


def test_state_is_cut_or_zero_padded(root, cfg, caplog):
    big = dataclasses.replace(cfg, action_head=dataclasses.replace(cfg.action_head, state_dim=6))
    with caplog.at_level("INFO"):
        ds = W2VLADataset(root, big, CAMS)
    assert "padding with zeros" in caplog.text
    s = ds[14]
    assert s["state"].shape == (6,) and s["state"][4:].abs().sum() == 0  # padded dims normalize to 0
    small = dataclasses.replace(cfg, action_head=dataclasses.replace(cfg.action_head, state_dim=2))
    ds2 = W2VLADataset(root, small, CAMS)
    raw = LeRobotReader(root).column("observation.state")[14, :2]
    np.testing.assert_allclose(ds2.normalizers["state"].unnormalize(ds2[14]["state"].numpy()), raw, atol=1e-5)
    none = dataclasses.replace(cfg, action_head=dataclasses.replace(cfg.action_head, state_dim=0))
    assert W2VLADataset(root, none, CAMS)[0]["state"] is None


def test_cot_annotations_and_collate(root, cfg, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from w2vla_core.model import W2VLA

    ann = tmp_path / "with_cot"
    shutil.copytree(root, ann)
    (ann / COT_PATH).parent.mkdir(parents=True)
    pq.write_table(
        pa.table(
            {
                "episode_index": [0, 0, 1],
                "frame_index": [0, 1, 0],
                "cot": [
                    "Subtask: reach. Reasoning: far. Wrist: open.",
                    "Subtask: reach. Reasoning: near. Wrist: open.",
                    "Subtask: push. Reasoning: go. Wrist: closed.",
                ],
            }
        ),
        str(ann / COT_PATH),
    )
    ds = W2VLADataset(ann, cfg, CAMS)
    assert ds.has_cot and ds[1]["cot"].startswith("Subtask: reach") and ds[2]["cot"] is None
    assert ds[12]["cot"].startswith("Subtask: push") and ds[12]["instruction"] == "push the blue button"
    assert not W2VLADataset(ann, cfg, CAMS, cot=False).has_cot
    assert not W2VLADataset(ann, cfg, CAMS, episodes=[2]).has_cot  # no annotated frame in episode 2
    b = collate([ds[i] for i in (0, 2, 11, 12)])
    b.validate(cfg, training=True)
    assert b.cot[1] is None and b.action_mask.dtype == torch.bool and b.action_mask.shape == (4, 8)
    assert b.wrist_history["wrist"].shape == (4, 3, 8, 32, 32) and b.images["main"].shape == (4, 3, 64, 64)
    torch.manual_seed(0)
    out = W2VLA(cfg)(b)
    assert all(torch.isfinite(v) for v in out.values()) and out["cot"] > 0


def test_camera_map_and_errors(root, cfg):
    assert parse_camera_map("main=corner,wrist=observation.images.gripperPOV") == {
        "main": "observation.images.corner",
        "wrist": "observation.images.gripperPOV",
    }
    assert infer_camera_map(["observation.images.main", "observation.images.wrist"], cfg) == CAMS
    assert infer_camera_map(["observation.images.corner", "observation.images.gripperPOV"], cfg) == {
        "main": "observation.images.corner",
        "wrist": "observation.images.gripperPOV",
    }
    with pytest.raises(ValueError, match="pass camera_map"):
        infer_camera_map(["observation.images.a", "observation.images.b"], cfg)
    assert W2VLADataset(root, cfg).camera_map == CAMS
    with pytest.raises(ValueError, match="camera_map\\['wrist'\\]"):
        W2VLADataset(root, cfg, {"main": CAMS["main"], "wrist": "observation.images.top"})
    wrong = dataclasses.replace(cfg, action_head=dataclasses.replace(cfg.action_head, action_dim=7))
    with pytest.raises(ValueError, match="action_dim=4"):
        W2VLADataset(root, wrong, CAMS)


def test_normalizers_from_meta_and_computed(root, cfg):
    r = LeRobotReader(root)
    meta = compute_normalizers(r, cfg, source="meta")
    comp = compute_normalizers(r, cfg, source="compute")
    for k in ("action", "state"):
        np.testing.assert_allclose(meta[k].stats.min, comp[k].stats.min, atol=1e-6)
        np.testing.assert_allclose(meta[k].stats.max, comp[k].stats.max, atol=1e-6)
        np.testing.assert_allclose(meta[k].stats.mean, comp[k].stats.mean, atol=1e-5)
    a = W2VLADataset(root, cfg, CAMS)[5]["actions"]
    assert a.abs().max() <= 1.0 + 1e-6  # min_max -> [-1, 1]


def test_video_mode_samples_match_image_mode(tmp_path, cfg):
    pytest.importorskip("av")
    img = write_demo_dataset(tmp_path / "img", episodes=2, length=10)
    vid = write_demo_dataset(tmp_path / "vid", episodes=2, length=10, use_videos=True)
    a, b = W2VLADataset(img, cfg, CAMS), W2VLADataset(vid, cfg, CAMS)
    for i in (0, 9, 13):
        sa, sb = a[i], b[i]
        assert (sa["wrist_history"]["wrist"] - sb["wrist_history"]["wrist"]).abs().mean() < 0.02
        assert (sa["images"]["main"] - sb["images"]["main"]).abs().mean() < 0.02
        assert torch.equal(sa["actions"], sb["actions"])


# ------------------------------------------------------------------------------------ official W2-VLA-CoT labels
def _text(ep: int, j: int) -> str:
    return f"Subtask: step {j} of episode {ep}.\nReasoning: frame {j}.\nWrist: gripper open."


def _write_labels(label_root, dataset_root, lengths, *, num_frames=None, object_dtype=False, nested=True):
    """Official-release npz files: <labels>/<dataset folder name>/episode_XXXXXX.npz."""
    folder = label_root / dataset_root.name if nested else label_root
    folder.mkdir(parents=True, exist_ok=True)
    for ep, n in enumerate(lengths):
        texts = np.array([_text(ep, j) for j in range(n)], dtype=object if object_dtype else None)
        nf = n if num_frames is None else num_frames.get(ep, n)
        np.savez(
            folder / f"episode_{ep:06d}.npz",
            schema_version=np.array("1"),
            episode_index=np.int64(ep),
            num_frames=np.int64(nf),
            task=np.array("pick"),
            cot_train_text=texts,
            cot_subtask=np.array([f"step {j}" for j in range(n)]),
            cot_reasoning=np.array(["r"] * n),
            cot_wrist_focus=np.array(["w"] * n),
        )
    return label_root


def test_official_cot_labels_reach_the_batch_for_the_right_frames(root, cfg, tmp_path):
    labels = _write_labels(tmp_path / "W2-VLA-CoT", root, LENGTHS)
    ds = W2VLADataset(root, cfg, CAMS, cot_labels=labels)
    assert ds.has_cot and len(ds.cot) == sum(LENGTHS)
    starts = [0, 12, 21]
    for ep, j in ((0, 0), (0, 11), (1, 0), (1, 8), (2, 5), (2, 13)):
        assert ds[starts[ep] + j]["cot"] == _text(ep, j)
    b = collate([ds[3], ds[12 + 4], ds[21 + 13]])
    assert b.cot == [_text(0, 3), _text(1, 4), _text(2, 13)]
    # Object arrays (allow_pickle) and a flat folder of episode files read the same; a held-out subset too.
    flat = _write_labels(tmp_path / "flat", root, LENGTHS, object_dtype=True, nested=False)
    sub = W2VLADataset(root, cfg, CAMS, cot_labels=flat, episodes=[1])
    assert sub[4]["cot"] == _text(1, 4) and len(sub.cot) == LENGTHS[1]


def test_official_cot_labels_length_mismatch_and_missing_file_name_the_episode(root, cfg, tmp_path):
    bad = _write_labels(tmp_path / "bad", root, LENGTHS, num_frames={1: 10})
    with pytest.raises(ValueError, match=r"episode 1 .*num_frames = 10 but the LeRobot episode has 9 frames"):
        W2VLADataset(root, cfg, CAMS, cot_labels=bad)
    short = _write_labels(tmp_path / "short", root, [12, 8, 14], num_frames={1: 9})  # 8 texts, num_frames 9
    with pytest.raises(ValueError, match=r"episode 1 .*cot_train_text has 8 entries, num_frames = 9"):
        W2VLADataset(root, cfg, CAMS, cot_labels=short)
    gone = _write_labels(tmp_path / "gone", root, LENGTHS)
    (gone / root.name / "episode_000002.npz").unlink()
    with pytest.raises(FileNotFoundError, match=r"1 episode\(s\) \(2\).*episode_000002.npz"):
        W2VLADataset(root, cfg, CAMS, cot_labels=gone)
    part = W2VLADataset(root, cfg, CAMS, cot_labels=gone, cot_labels_missing="skip")
    assert part[21]["cot"] is None and part[0]["cot"] == _text(0, 0)
    with pytest.raises(FileNotFoundError, match="official layout"):
        W2VLADataset(root, cfg, CAMS, cot_labels=tmp_path)


# ------------------------------------------------------------------------------------ official wrist-loss weights
def test_wrist_weight_is_zero_when_the_future_runs_past_the_episode_end(root, cfg):
    """LIBERO rule (stride 1, k = h = 8): weight 1 iff t + 8 <= last frame; collate makes it a (B,) float32."""
    ds = W2VLADataset(root, cfg, CAMS)
    h = cfg.history_len
    n0 = LENGTHS[0]  # episode 0: frames 0..11
    assert [ds[t]["wrist_weight"] for t in range(n0)] == [1.0 if t + h <= n0 - 1 else 0.0 for t in range(n0)]
    assert ds[2]["wrist_weight"] == 1.0 and ds[n0 - 2]["wrist_weight"] == 0.0
    assert ds[12]["wrist_weight"] == 1.0 and ds[12 + 1]["wrist_weight"] == 0.0  # episode 1 (9 frames): only t = 0
    b = collate([ds[2], ds[n0 - 2], ds[n0 - 1]])
    assert b.wrist_weight.dtype == torch.float32 and b.wrist_weight.tolist() == [1.0, 0.0, 0.0]
    b.validate(cfg, training=True)
    b2 = b.to("cpu", dtype=torch.bfloat16)
    assert b2.wrist_weight.dtype == torch.float32 and b2.wrist_weight.tolist() == [1.0, 0.0, 0.0]
    b.wrist_weight = torch.ones(2)
    with pytest.raises(ValueError, match=r"wrist_weight: expected float32 \(3,\)"):
        b.validate(cfg)


def test_wrist_weight_and_future_clip_stride_2_follow_the_robotwin_loader(root, cfg):
    """RoboTwin rule (stride 2, k = 16), written out from subtask_m2w_robotwin_datasets.py."""
    cfg2 = dataclasses.replace(cfg, history_stride=2)
    ds = W2VLADataset(root, cfg2, CAMS)
    h, st = cfg2.history_len, 2
    ep = ds.reader.episode(2)
    n = ep.length
    for j in range(n):
        fut_end = min(j + 16, n - 1)
        hist = np.clip(np.arange(j - (h - 1) * st, j + 1, st), 0, n - 1)
        fut = np.clip(np.arange(fut_end - (h - 1) * st, fut_end + 1, st), 0, n - 1)
        w = min(np.unique(hist).size, np.unique(fut[fut > j]).size) / h
        s = ds[ep.start + j]
        assert s["wrist_weight"] == pytest.approx(w), j
        assert _frame_ids(s["wrist_future"]["wrist"], 2) == fut.tolist(), j


def test_an_empty_cot_train_text_falls_back_in_the_official_robotwin_order(tmp_path):
    """The official RoboTwin loader (`_cot_target`) tries cot_train_text, then cot_text, then the decomposed
    "Subtask / Reasoning / Wrist" fields; w2vla skipped cot_text, so a frame with only cot_text trained on the
    decomposed text (or on nothing)."""
    from w2vla_core.data.cot_labels import read_episode_labels

    path = tmp_path / "episode_000000.npz"
    np.savez(
        path,
        num_frames=np.int64(4),
        cot_train_text=np.array(["train 0", "", "", ""], dtype=object),
        cot_text=np.array(["text 0", "text 1", "", ""], dtype=object),
        cot_subtask=np.array(["s0", "s1", "s2", ""], dtype=object),
        cot_reasoning=np.array(["r0", "r1", "r2", ""], dtype=object),
        cot_wrist_focus=np.array(["w0", "w1", "w2", ""], dtype=object),
    )
    got = read_episode_labels(path, 0, 4)
    assert got == ["train 0", "text 1", "Subtask: s2. Reasoning: r2. Wrist: w2.", None]
