"""Tests of w2vla_core.data.normalization (numpy and torch paths, stats I/O)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from w2vla_core.config import NORM_MODES
from w2vla_core.data.normalization import (
    NORMALIZATION_FILENAME,
    Q99_CLAMP,
    FeatureStats,
    Normalizer,
    load_lerobot_stats,
    load_stats,
    save_stats,
)

D = 5


@pytest.fixture
def data() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.normal(size=(500, D)) * np.arange(1, D + 1) + np.arange(D)  # (500, D)


def _inside_q(x: np.ndarray, s: FeatureStats) -> np.ndarray:
    return x[np.all((x >= s.q01) & (x <= s.q99), axis=1)]


@pytest.mark.parametrize("mode", [m for m in NORM_MODES if m != "binary"])
def test_round_trip_each_mode(data: np.ndarray, mode: str) -> None:
    stats = FeatureStats.from_array(data)
    norm = Normalizer(stats, modes=(mode,))
    x = _inside_q(data, stats) if mode == "q99" else data
    y = norm.normalize(x)
    assert y.dtype == np.float32 and y.shape == x.shape
    np.testing.assert_allclose(norm.unnormalize(y), x, rtol=1e-6, atol=1e-5)
    # Same round trip in float64-exact terms up to float32 output precision.
    assert np.all(np.isfinite(y))


def test_min_max_range_and_formula(data: np.ndarray) -> None:
    s = FeatureStats.from_array(data)
    y = Normalizer(s, "min_max").normalize(data)
    np.testing.assert_allclose(y.min(axis=0), -1.0, atol=1e-6)
    np.testing.assert_allclose(y.max(axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(y, 2 * (data - s.min) / (s.max - s.min) - 1, atol=1e-6)


def test_mean_std_formula(data: np.ndarray) -> None:
    s = FeatureStats.from_array(data)
    y = Normalizer(s, "mean_std").normalize(data)
    np.testing.assert_allclose(y, (data - s.mean) / s.std, atol=1e-5)
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=0), 1.0, atol=1e-5)


def test_q99_clamps_outliers(data: np.ndarray) -> None:
    s = FeatureStats.from_array(data)
    norm = Normalizer(s, "q99")
    x = np.stack([s.q99 + 100 * (s.q99 - s.q01), s.q01 - 100 * (s.q99 - s.q01)])  # (2, D)
    y = norm.normalize(x)
    np.testing.assert_allclose(y[0], Q99_CLAMP)
    np.testing.assert_allclose(y[1], -Q99_CLAMP)
    yd = norm.normalize(data)
    assert yd.max() <= Q99_CLAMP + 1e-6 and yd.min() >= -Q99_CLAMP - 1e-6
    np.testing.assert_allclose(norm.normalize(s.q01[None]), -1.0, atol=1e-6)
    np.testing.assert_allclose(norm.normalize(s.q99[None]), 1.0, atol=1e-6)


@pytest.mark.parametrize("mode", NORM_MODES)
def test_constant_dims_are_finite(mode: str) -> None:
    x = np.full((50, 3), 0.3)
    x[:, 1] = 1.0 if mode == "binary" else -4.0
    s = FeatureStats.from_array(x)
    norm = Normalizer(s, mode)
    y = norm.normalize(x)
    back = norm.unnormalize(y)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(back))
    probe = np.array([[7.0, -7.0, 0.0]])
    assert np.all(np.isfinite(norm.normalize(probe))) and np.all(np.isfinite(norm.unnormalize(probe)))
    if mode == "min_max":
        np.testing.assert_array_equal(y, 0.0)
        np.testing.assert_allclose(norm.unnormalize(np.array([[0.5, -0.9, 1.0]])), s.min[None], atol=1e-7)
    if mode in ("q99", "mean_std", "identity"):
        np.testing.assert_allclose(y, x, atol=1e-7)  # pass-through
        np.testing.assert_allclose(norm.normalize(probe), probe)
    np.testing.assert_allclose(back, x, atol=1e-6)


@pytest.mark.parametrize("lo,hi", [(0.0, 1.0), (-1.0, 1.0)])
def test_binary_round_trip_exact(lo: float, hi: float) -> None:
    rng = np.random.default_rng(1)
    x = np.where(rng.random((200, 2)) > 0.5, hi, lo)
    norm = Normalizer(FeatureStats.from_array(x), "binary")
    y = norm.normalize(x)
    assert set(np.unique(y).tolist()) == {-1.0, 1.0}
    np.testing.assert_array_equal(y, np.where(x == hi, 1.0, -1.0))
    np.testing.assert_array_equal(norm.unnormalize(y), x)
    # Model outputs are continuous: sign decides.
    np.testing.assert_array_equal(norm.unnormalize(np.array([[0.2, -0.01]])), [[hi, lo]])


def test_binary_threshold_override() -> None:
    x = np.array([[0.0], [1.0]])
    norm = Normalizer(FeatureStats.from_array(x), "binary", binary_threshold=0.49)
    np.testing.assert_array_equal(norm.normalize(np.array([[0.495], [0.48]])), [[1.0], [-1.0]])
    assert Normalizer.from_dict(norm.to_dict()).binary_threshold == pytest.approx(0.49)


def test_mixed_modes_per_dimension(data: np.ndarray) -> None:
    x = data.copy()
    x[:, 3] = (x[:, 3] > np.median(x[:, 3])).astype(np.float64)  # a gripper in {0, 1}
    s = FeatureStats.from_array(x)
    modes = ("min_max", "mean_std", "identity", "binary", "q99")
    norm = Normalizer(s, modes)
    assert norm.per_dim_modes == modes
    y = norm.normalize(x)
    np.testing.assert_allclose(y[:, 0], 2 * (x[:, 0] - s.min[0]) / (s.max[0] - s.min[0]) - 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 1], (x[:, 1] - s.mean[1]) / s.std[1], atol=1e-5)
    np.testing.assert_allclose(y[:, 2], x[:, 2], atol=1e-6)
    np.testing.assert_array_equal(y[:, 3], np.where(x[:, 3] > 0.5, 1.0, -1.0))
    inside = (x[:, 4] >= s.q01[4]) & (x[:, 4] <= s.q99[4])
    back = norm.unnormalize(y)
    np.testing.assert_allclose(back[:, :4], x[:, :4], atol=1e-5)
    np.testing.assert_allclose(back[inside, 4], x[inside, 4], atol=1e-5)


def test_any_leading_shape(data: np.ndarray) -> None:
    norm = Normalizer(FeatureStats.from_array(data), "min_max")
    x = data[:24].reshape(2, 3, 4, D)  # (B, T, H, D)
    y = norm.normalize(x)
    assert y.shape == x.shape
    np.testing.assert_allclose(y.reshape(-1, D), norm.normalize(data[:24]))
    assert norm.normalize(data[0]).shape == (D,)


def test_wrong_dim_raises(data: np.ndarray) -> None:
    norm = Normalizer(FeatureStats.from_array(data), "min_max")
    with pytest.raises(ValueError, match=rf"expected last dimension D={D}, got {D - 1}"):
        norm.normalize(np.zeros((3, D - 1)))
    with pytest.raises(ValueError, match=rf"expected last dimension D={D}, got {D + 2}"):
        norm.unnormalize(np.zeros((D + 2,)))
    with pytest.raises(ValueError, match="expected 1 or 5 entries, got 2"):
        Normalizer(FeatureStats.from_array(data), ("min_max", "q99"))
    with pytest.raises(ValueError, match="modes"):
        Normalizer(FeatureStats.from_array(data), "minmax")


def test_invalid_stats_raise() -> None:
    d = FeatureStats.from_array(np.arange(10.0)[:, None]).to_dict()
    d["mean"] = [float("nan")]
    with pytest.raises(ValueError, match="mean"):
        FeatureStats.from_dict(d)
    d = FeatureStats.from_array(np.arange(10.0)[:, None]).to_dict()
    d["std"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="std"):
        FeatureStats.from_dict(d)
    with pytest.raises(ValueError, match="finite"):
        FeatureStats.from_array(np.array([[1.0], [np.nan]]))


def test_from_lerobot_stats_entry(tmp_path) -> None:
    entry = {
        "min": [0.0, -1.0], "max": [1.0, 1.0], "mean": [0.5, 0.0], "std": [0.25, 0.5],
        "count": [120], "q01": [0.01, -0.98], "q10": [0.1, -0.8], "q50": [0.5, 0.0], "q90": [0.9, 0.8],
        "q99": [0.99, 0.98],
    }
    s = FeatureStats.from_dict(entry)
    assert s.dim == 2 and s.count == 120
    np.testing.assert_array_equal(s.q99, [0.99, 0.98])
    image = {k: [[[v]], [[v]], [[v]]] for k, v in (("min", 0.0), ("max", 1.0), ("mean", 0.4), ("std", 0.2),
                                                    ("q01", 0.0), ("q99", 1.0))}
    assert FeatureStats.from_dict({**image, "count": [3]}).dim == 3
    missing = dict(entry)
    del missing["q01"]
    with pytest.raises(ValueError, match="'q01'"):
        FeatureStats.from_dict(missing)
    # A whole stats.json file, as in meta/stats.json of a LeRobot v3 dataset.
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "stats.json").write_text(json.dumps({"action": entry, "observation.state": entry,
                                                               "observation.images.front": image}))
    got = load_lerobot_stats(tmp_path)
    assert set(got) == {"action", "observation.state"}
    with pytest.raises(ValueError, match="missing feature"):
        load_lerobot_stats(tmp_path, keys=("observation.velocity",))


def test_merge_equals_concatenation() -> None:
    rng = np.random.default_rng(2)
    a = rng.normal(size=(300, 4))
    b = rng.normal(loc=2.0, scale=3.0, size=(700, 4))
    merged = FeatureStats.merge([FeatureStats.from_array(a), FeatureStats.from_array(b)])
    full = FeatureStats.from_array(np.concatenate([a, b]))
    assert merged.count == 1000
    for key in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(getattr(merged, key), getattr(full, key), rtol=1e-10, atol=1e-12)
    # q01/q99 are count-weighted averages of the parts' quantiles: exact formula, approximate quantiles.
    sa, sb = FeatureStats.from_array(a), FeatureStats.from_array(b)
    np.testing.assert_allclose(merged.q99, 0.3 * sa.q99 + 0.7 * sb.q99)
    c = rng.normal(size=(4000, 4))
    d = rng.normal(size=(6000, 4))
    approx = FeatureStats.merge([FeatureStats.from_array(c), FeatureStats.from_array(d)])
    pooled = FeatureStats.from_array(np.concatenate([c, d]))
    np.testing.assert_allclose(approx.q01, pooled.q01, atol=0.1)
    np.testing.assert_allclose(approx.q99, pooled.q99, atol=0.1)
    with pytest.raises(ValueError, match="expected D=4, got 2"):
        FeatureStats.merge([full, FeatureStats.from_array(a[:, :2])])
    with pytest.raises(ValueError, match="count"):
        FeatureStats.merge([full, FeatureStats.from_dict({**full.to_dict(), "count": 0})])
    same = np.concatenate([a, a])
    np.testing.assert_allclose(FeatureStats.merge([FeatureStats.from_array(a)] * 2).q99,
                               FeatureStats.from_array(same).q99, atol=1e-9)


def test_json_save_load_round_trip(tmp_path, data: np.ndarray) -> None:
    action = Normalizer(FeatureStats.from_array(data), ("min_max", "q99", "mean_std", "binary", "identity"))
    state = Normalizer(FeatureStats.from_array(data[:, :2]), "mean_std")
    path = save_stats(tmp_path, {"action": action, "state": state})
    assert path.name == NORMALIZATION_FILENAME and path.exists()
    json.loads(path.read_text())  # valid JSON
    loaded = load_stats(path)
    assert set(loaded) == {"action", "state"}
    assert loaded["action"].modes == action.modes and loaded["state"].dim == 2
    for key in ("mean", "std", "min", "max", "q01", "q99"):
        np.testing.assert_array_equal(getattr(loaded["action"].stats, key), getattr(action.stats, key))
    np.testing.assert_array_equal(loaded["action"].normalize(data), action.normalize(data))
    np.testing.assert_array_equal(load_stats(tmp_path)["state"].unnormalize(data[:, :2]),
                                  state.unnormalize(data[:, :2]))
    assert Normalizer.from_dict(json.loads(json.dumps(action.to_dict()))).modes == action.modes
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="expected"):
        load_stats(tmp_path / "bad.json")


def test_torch_variants_match_numpy(data: np.ndarray) -> None:
    torch = pytest.importorskip("torch")
    x = data.copy()
    x[:, 3] = (x[:, 3] > 3.0).astype(np.float64)
    x[:, 4] = 2.0  # constant dimension
    norm = Normalizer(FeatureStats.from_array(x), ("q99", "mean_std", "min_max", "binary", "min_max"))
    probe = np.concatenate([x, x[:5] * 50])  # includes outliers for the q99 clamp
    y_np = norm.normalize(probe)
    y_t = norm.normalize_torch(torch.as_tensor(probe, dtype=torch.float32).reshape(5, -1, D))
    assert y_t.dtype == torch.float32
    np.testing.assert_allclose(y_t.reshape(-1, D).numpy(), y_np, rtol=1e-5, atol=1e-5)
    out = np.random.default_rng(3).normal(size=(7, D)).astype(np.float32)
    np.testing.assert_allclose(norm.unnormalize_torch(torch.from_numpy(out)).numpy(), norm.unnormalize(out),
                               rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match=rf"expected last dimension D={D}, got 2"):
        norm.normalize_torch(torch.zeros(3, 2))


def test_importing_does_not_load_torch() -> None:
    import subprocess

    code = ("import sys, w2vla_core.data.normalization, w2vla_core.data.history; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
