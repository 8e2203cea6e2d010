"""StarVLA dialect end to end against the real tiny engine (shared server of test_http_real_engine): a batch of
examples in the flat LIBERO form gets (B, H, A) actions equal to in-process inference on each example's own
history; error replies keep the connection."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("websockets")

from test_http_real_engine import REAL_TOKEN, assert_matches_reference, real_server
from test_starvla_transport import StarVLAStyleClient
from w2vla_client.types import Observation

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


def test_starvla_batch_against_the_real_engine():
    srv, testing = real_server()
    md = srv.metadata
    c = StarVLAStyleClient(srv.handles["starvla"].port, api_key=REAL_TOKEN)
    try:
        assert c.metadata["action_chunk_size"] == md.action_horizon and c.metadata["image_views"] == ["main", "wrist"]
        rng = np.random.default_rng(5)
        seen = {0: [], 1: []}
        for step in range(2):
            exs = [{"image": [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2)],
                    "lang": f"task {i}", "state": rng.uniform(-1, 1, (1, md.state_dim)).astype(np.float32)}
                   for i in range(2)]
            r = c.predict_action({"examples": exs, "unnorm_key": None, "do_sample": False})
            assert r["status"] == "ok" and r["data"]["actions"].shape == (2, md.action_horizon, md.action_dim)
            for i, ex in enumerate(exs):
                seen[i].append(Observation(images={"main": ex["image"][0], "wrist": ex["image"][1]},
                                           state=ex["state"].reshape(-1), instruction=ex["lang"],
                                           session_id=r["data"]["session_ids"][i], step=step))
                assert_matches_reference(testing, srv.engine, seen[i], r["data"]["actions"][i])
        r = c.predict_action({"type": "infer", "request_id": "e",
                              "payload": {"examples": [{"image": exs[0]["image"][:1], "lang": "x"}]}})
        assert r["ok"] is False and r["error"]["field"] == "examples[0].image" and r["request_id"] == "e"
        assert c.predict_action({"type": "ping", "request_id": "p"})["ok"] is True
    finally:
        c.close()
