"""A dataset that does not fit the options given for it is one line on stderr and exit status 2, never a
traceback: `--stats-source meta` without meta/stats.json, a `--camera-map` naming an unknown view or camera, camera
names nothing can be matched to; statistics computed because stats.json is missing are logged; the camera-map hint
proposes a different camera for each view."""

from __future__ import annotations

import logging
import shutil

import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("accelerate")

from w2vla_core.config import get_config
from w2vla_core.data.dataset import DatasetError, compute_normalizers, infer_camera_map
from w2vla_core.data.lerobot import LeRobotReader
from w2vla_core.data.lerobot_writer import write_demo_dataset
from w2vla_core.train.cli import main

CAMS = "main=observation.images.main,wrist=observation.images.wrist"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return write_demo_dataset(tmp_path_factory.mktemp("errs") / "ds", episodes=2, length=[8, 9], fps=15)


@pytest.fixture(scope="module")
def no_stats(root, tmp_path_factory):
    dst = tmp_path_factory.mktemp("nostats") / "ds"
    shutil.copytree(root, dst)
    (dst / "meta" / "stats.json").unlink()
    return dst


def _train(ds, out, *extra: str) -> list[str]:
    return ["--preset", "tiny", "--dataset", str(ds), "--out", str(out), "--steps", "1", "--batch-size", "1",
            "--no-progress", "--no-tensorboard", *extra]  # fmt: skip


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert last.startswith("w2vla-train: error: ")
    return last


def test_stats_source_meta_without_stats_json_is_one_line(no_stats, tmp_path, capsys):
    rc = main(_train(no_stats, tmp_path / "run", "--camera-map", CAMS, "--stats-source", "meta"))
    assert rc == 2
    line = _one_line_error(capsys)
    assert "--stats-source meta" in line and "stats.json" in line and "does not exist" in line


def test_missing_stats_json_is_computed_and_logged(no_stats, caplog):
    reader = LeRobotReader(no_stats)
    with caplog.at_level(logging.WARNING, logger="w2vla_core.data.dataset"):
        norms = compute_normalizers(reader, get_config("tiny"), source="auto")
    assert "action" in norms
    assert any("stats.json" in r.getMessage() and "computing" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    ("camera_map", "words"),
    [
        ("main=observation.images.main,wrist=observation.images.nope", ["camera_map['wrist']", "nope"]),
        (CAMS + ",left=observation.images.main", ["unknown views", "left"]),
    ],
)
def test_a_bad_camera_map_is_one_line(root, tmp_path, capsys, camera_map, words):
    rc = main(_train(root, tmp_path / "run", "--camera-map", camera_map))
    assert rc == 2
    line = _one_line_error(capsys)
    for w in words:
        assert w in line


def test_unmatched_camera_names_suggest_distinct_cameras():
    cams = ["observation.images.cam_a", "observation.images.cam_b"]
    with pytest.raises(DatasetError, match="--camera-map") as e:
        infer_camera_map(cams, get_config("tiny"))
    hint = str(e.value).rsplit("e.g. ", 1)[1]
    pairs = dict(p.split("=") for p in hint.split(","))
    assert sorted(pairs.values()) == ["cam_a", "cam_b"]  # one camera per view, not the same one twice
