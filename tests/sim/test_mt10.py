"""`w2vla-eval --suite mt10` and `w2vla-sim record --env mt10`: Meta-World's MT10 set, per-task results and their
mean, the bar chart, JSON lines and --resume, through a real server (the bundled pick-place checkpoint, which is not
an MT10 policy: success is reported, never asserted) and the real client."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

pytest.importorskip("metaworld")

from w2vla_sim import cli, mt10  # noqa: E402
from w2vla_sim import eval as ev  # noqa: E402

ASSET = Path(__file__).resolve().parents[2] / "w2vla_sim" / "assets" / "tiny"


def test_the_task_list_is_metaworlds_mt10_in_its_order():
    from metaworld import env_dict

    assert list(mt10.MT10_TASKS) == list(env_dict.MT10_V3)


def test_tasks_by_index_short_name_and_full_name_in_the_order_given():
    assert mt10.parse_tasks(None) == list(mt10.MT10_TASKS)
    assert mt10.parse_tasks("9, reach,push-v3,0") == ["window-close-v3", "reach-v3", "push-v3"]
    with pytest.raises(ValueError, match="index 10 out of range"):
        mt10.parse_tasks("10")
    with pytest.raises(ValueError, match="'hammer' is not an MT10 task"):
        mt10.parse_tasks("hammer")


def test_record_and_expert_expand_mt10_to_the_ten_envs():
    assert cli._expand(["mt10"]) == [f"metaworld/{t}" for t in mt10.MT10_TASKS]
    assert cli._expand(["metaworld/hammer-v3", "mt10"])[:2] == ["metaworld/hammer-v3", "metaworld/reach-v3"]
    assert cli._expand(None) is None


def test_summary_means_over_tasks_and_pools_episodes():
    rows = [
        {"task": "reach-v3", "successes": 4, "episodes": 4, "success_rate": 1.0},
        {"task": "push-v3", "successes": 1, "episodes": 4, "success_rate": 0.25},
    ]
    s = mt10.summarize(rows, 4)
    assert s["mean_task_success"] == 0.625 and s["successes"] == 5 and s["episodes"] == 8
    assert s["success_ci95"] == [round(v, 4) for v in ev.wilson(5, 8)]
    assert s["all_tasks"] is False and s["protocol"].startswith("SUBSET of MT10: 2 of 10 tasks")


@pytest.fixture(scope="module")
def server():
    import torch

    from w2vla_server.testing import start_server

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with start_server(ckpt=ASSET, transports=("grpc",)) as srv:
            yield srv
    finally:
        torch.set_num_threads(threads)


def _run(server, out, *extra):
    from w2vla_sim.cli import eval_main

    argv = ["--suite", "mt10", "--server", server.grpc_address, "--out", str(out), "--latency-ms", "20"]
    return eval_main(argv + ["--tasks", "reach,1", "--max-steps", "10", *extra])


@pytest.mark.skipif(not (ASSET / "config.json").is_file(), reason="no bundled checkpoint")
def test_a_two_task_run_writes_per_task_results_a_chart_and_resumes(server, tmp_path, capsys):
    out = tmp_path / "mt10"
    assert _run(server, out, "--episodes", "1") == 0
    text = capsys.readouterr().out
    s = json.loads(text.strip().splitlines()[-1])
    assert [t["task"] for t in s["tasks"]] == ["reach-v3", "push-v3"] and [t["task_id"] for t in s["tasks"]] == [0, 1]
    assert s["suite"] == "mt10" and s["all_tasks"] is False and "SUBSET" in s["protocol"]
    assert s["episodes"] == 2 and s["latency"] == "fixed 20 ms" and s["max_steps"] == 10
    assert s["mean_task_success"] == sum(t["success_rate"] for t in s["tasks"]) / 2
    assert "reach-v3" in text and "mean over tasks" in text
    for task in ("reach-v3", "push-v3"):
        lines = (out / "episodes" / f"{task}.jsonl").read_text().splitlines()
        assert json.loads(lines[0])["run"]["env"] == f"metaworld/{task}" and len(lines) == 2
    png = out / "success.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["tasks"] == s["tasks"]
    # The same --out again without --resume is refused, naming what it holds; with --resume only new layouts run.
    assert _run(server, out, "--episodes", "2") == 2
    assert "--resume" in capsys.readouterr().err
    assert _run(server, out, "--episodes", "2", "--resume") == 0
    s2 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [t["episodes_resumed"] for t in s2["tasks"]] == [1, 1] and s2["episodes"] == 4
    assert len((out / "episodes" / "reach-v3.jsonl").read_text().splitlines()) == 3


def test_env_and_results_flags_are_refused_with_the_suite(tmp_path, capsys):
    from w2vla_sim.cli import eval_main

    for flag, value in (("--env", "metaworld/reach-v3"), ("--results", str(tmp_path / "r.jsonl"))):
        with pytest.raises(SystemExit) as e:
            eval_main(["--suite", "mt10", "--out", str(tmp_path), flag, value])
        assert e.value.code == 2 and flag in capsys.readouterr().err
