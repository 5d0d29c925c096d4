"""Tests of the adaptive action grids (action_tokenizer.py): fixture parity, edges, adaptation, properties."""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.stats import norm, truncnorm

from spatialvla.action_tokenizer import LinearActionTokenizer, SpatialActionTokenizer
from spatialvla.train.grids import fit_gaussians, gaussian_grids, quantile_grids

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "official_a"
REFERENCE = Path(__file__).resolve().parents[1] / "assets" / "reference"
needs_fixture = pytest.mark.usefixtures("fixture_dir")  # conftest: fails naming the path when absent
needs_reference = pytest.mark.usefixtures("fixture_dir")  # checks assets/reference as well
TINY_BINS = {
    "translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
    "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4},
    "gripper": 2,
    "total": 130,
}
FIRST_ACTION_ID = 1239  # the fixture's action_token_begin_idx
RANGES = {
    "theta": (0.0, math.pi),
    "phi": (-math.pi, math.pi),
    "r": (0.0, math.sqrt(3.0)),
    "roll": (-1.0, 1.0),
    "pitch": (-1.0, 1.0),
    "yaw": (-1.0, 1.0),
}
# bridge-like Gaussians so the property tests do not need the shared folder
SYNTHETIC_GS = {
    "x": {"mu": 0.0, "sigma": 0.3},
    "y": {"mu": 0.0, "sigma": 0.3},
    "z": {"mu": -0.2, "sigma": 0.4},
    "theta": {"mu": 2.0, "sigma": 0.8},
    "phi": {"mu": 0.1, "sigma": 1.8},
    "r": {"mu": 0.5, "sigma": 0.3},
    "roll": {"mu": 0.0, "sigma": 0.3},
    "pitch": {"mu": 0.1, "sigma": 0.33},
    "yaw": {"mu": 0.0, "sigma": 0.3},
}
SMALL_BINS = {
    "translation": {"theta_bins": 5, "phi_bins": 7, "r_bins": 3},
    "rotation": {"roll_bins": 4, "pitch_bins": 6, "yaw_bins": 3},
    "gripper": 2,
}


def _load_json(path: Path) -> dict:
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def expected():
    return np.load(FIXTURE / "expected.npz")


@pytest.fixture(scope="module")
def actions_test_set():
    return np.load(FIXTURE / "inputs" / "action_test_set.npy")


@pytest.fixture(scope="module")
def gs_bridge():
    return _load_json(REFERENCE / "gs_bridge.json")


@pytest.fixture(scope="module")
def small_tok():
    return gaussian_grids(SYNTHETIC_GS, SMALL_BINS)


# ------------------------------------------------------------------------------------ fixture parity
@needs_fixture
def test_released_grid_token_offsets_match(expected, actions_test_set, gs_bridge):
    tok = gaussian_grids(gs_bridge)
    assert tok.vocab_size == 8194
    offsets = tok.encode(actions_test_set)
    assert offsets.dtype == np.int64 and offsets.shape == (1000, 3)
    assert (offsets == expected["act_real/token_offsets"]).all(axis=1).sum() == 1000


@needs_fixture
def test_released_grid_decode_matches(expected, gs_bridge):
    tok = gaussian_grids(gs_bridge)
    decoded = tok.decode(expected["act_real/sample_offsets"])
    np.testing.assert_allclose(decoded, expected["act_real/sample_decoded"], rtol=0, atol=1e-9)


@needs_fixture
def test_released_bin_policy_matches_fixture_edges(gs_bridge):
    tok = gaussian_grids(gs_bridge)
    fixture_policy = _load_json(FIXTURE / "expected.json")["act_real"]["bin_policy"]
    for group, lists in fixture_policy.items():
        for key, edges in lists.items():
            np.testing.assert_allclose(tok.bin_policy[group][key], edges, rtol=0, atol=1e-12)


@needs_fixture
def test_tiny_grid_token_ids_and_all_valid_decode(expected, actions_test_set, gs_bridge):
    tok = gaussian_grids(gs_bridge, TINY_BINS, min_sigma=0.0)
    assert tok.vocab_size == 130
    assert (tok.encode(actions_test_set) == expected["act/token_ids"] - FIRST_ACTION_ID).all()
    decoded = tok.decode(expected["act/all_valid_ids"] - FIRST_ACTION_ID)
    np.testing.assert_allclose(decoded, expected["act/all_valid_decoded"], rtol=0, atol=1e-9)
    roundtrip = tok.decode(tok.encode(actions_test_set))
    np.testing.assert_allclose(roundtrip, expected["act/roundtrip_decoded"], rtol=0, atol=1e-9)


@needs_fixture
def test_checkpoint_bin_policy_loads_and_encodes_the_same(expected, actions_test_set, gs_bridge):
    config = _load_json(FIXTURE / "checkpoint" / "processor_config.json")
    tok = SpatialActionTokenizer.from_bin_policy(config["bin_policy"], config["action_config"]["num_bins"])
    assert tok == gaussian_grids(gs_bridge, TINY_BINS)
    assert (tok.encode(actions_test_set) == expected["act/token_ids"] - FIRST_ACTION_ID).all()
    # loaded verbatim, never recomputed
    assert tok.bin_policy["rotation"]["roll_bins"] == config["bin_policy"]["rotation"]["roll_bins"]


@needs_fixture
def test_out_of_range_clip_rule_and_raise(expected, gs_bridge):
    tok = gaussian_grids(gs_bridge, TINY_BINS)
    bad = expected["act/out_of_range_ids"] - FIRST_ACTION_ID
    decoded = tok.decode(bad, on_invalid="clip")
    np.testing.assert_allclose(decoded, expected["act/out_of_range_decoded"], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match=r"positions \[\(0, 0\)"):
        tok.decode(bad)


@needs_fixture
def test_torch_encode_decode_on_fixture(expected, actions_test_set, gs_bridge):
    tok = gaussian_grids(gs_bridge)
    offsets = tok.encode(torch.from_numpy(actions_test_set))
    assert offsets.dtype == torch.int64
    assert torch.equal(offsets, torch.from_numpy(expected["act_real/token_offsets"]))
    decoded = tok.decode(torch.from_numpy(expected["act_real/sample_offsets"]))
    np.testing.assert_allclose(decoded.numpy(), expected["act_real/sample_decoded"], rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------ edges
def _independent_edges(mu: float, sigma: float, lo: float, hi: float, m: int) -> np.ndarray:
    """The grid formula of docs/DESIGN.md section 4 via scipy's truncated normal: equal-mass quantiles of N(mu, sigma) on [lo, hi]."""
    a, b = (lo - mu) / sigma, (hi - mu) / sigma
    inner = truncnorm.ppf(np.arange(1, m) / m, a, b, loc=mu, scale=sigma)
    return np.concatenate([[lo], inner, [hi]])


@needs_reference
@pytest.mark.parametrize("gs_file", ["gs_bridge.json", "gs_fractal.json", "gs_spatialvla_plus.json"])
def test_edges_equal_independent_scipy_evaluation(gs_file):
    gaussians = _load_json(REFERENCE / gs_file)
    tok = gaussian_grids(gaussians)
    for name, (lo, hi) in RANGES.items():
        m = tok.bins[name]
        mu, sigma = gaussians[name]["mu"], gaussians[name]["sigma"]
        np.testing.assert_allclose(
            tok.edges[name], _independent_edges(mu, sigma, lo, hi, m), rtol=0, atol=1e-12
        )
        # and the literal cdf/ppf form of docs/DESIGN.md section 4
        dist = norm(mu, sigma)
        literal = np.clip(dist.ppf(np.linspace(dist.cdf(lo), dist.cdf(hi), m + 1)), lo, hi)
        np.testing.assert_array_equal(tok.edges[name], literal)


def test_min_sigma_floor_and_uniform():
    tok = gaussian_grids(SYNTHETIC_GS, SMALL_BINS, min_sigma=5.0)
    wide = _independent_edges(0.0, 5.0, -1.0, 1.0, 4)
    np.testing.assert_allclose(tok.edges["roll"], wide, atol=1e-12)
    uni = SpatialActionTokenizer.uniform(SMALL_BINS)
    np.testing.assert_allclose(uni.edges["phi"], np.linspace(-math.pi, math.pi, 8))
    assert uni.vocab_size == 5 * 7 * 3 + 4 * 6 * 3 + 2


def test_num_bins_validation():
    with pytest.raises(ValueError, match="total"):
        SpatialActionTokenizer.uniform({**SMALL_BINS, "total": 7})
    with pytest.raises(ValueError, match="gripper"):
        SpatialActionTokenizer.uniform({**SMALL_BINS, "gripper": 3})


# ------------------------------------------------------------------------------------ conventions
def test_edge_value_goes_to_upper_bin_and_last_edge_to_last_bin():
    tok = SpatialActionTokenizer.uniform(TINY_BINS)
    actions = np.zeros((4, 7))
    actions[:, 3] = [-1.0, -0.5, 0.0, 1.0]  # roll edges are -1, -0.5, 0, 0.5, 1
    roll_index = (tok.encode(actions)[:, 1] - tok.num_translation) // 16
    assert roll_index.tolist() == [0, 1, 2, 3]


def _digitize_reference(tok: SpatialActionTokenizer, actions: np.ndarray) -> np.ndarray:
    """Straightforward re-implementation: ``np.digitize(v, edges) - 1`` clipped to ``[0, M-1]``."""
    x = np.clip(actions.astype(np.float64), -1, 1)
    values = {
        "theta": np.arctan2(np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2), x[:, 2]),
        "phi": np.arctan2(x[:, 1], x[:, 0]),
        "r": np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2),
        "roll": x[:, 3],
        "pitch": x[:, 4],
        "yaw": x[:, 5],
    }
    i = {n: np.clip(np.digitize(values[n], tok.edges[n]) - 1, 0, tok.bins[n] - 1) for n in values}
    b = tok.bins
    trans = (i["theta"] * b["phi"] + i["phi"]) * b["r"] + i["r"]
    rot = tok.num_translation + (i["roll"] * b["pitch"] + i["pitch"]) * b["yaw"] + i["yaw"]
    return np.stack([trans, rot, tok.num_translation + tok.num_rotation + (x[:, 6] >= 0.5)], 1)


# 5e-5 / 1e-4: several edges share a lookup cell; 1e-5: so many that binary search takes over
@pytest.mark.parametrize("roll_sigma", [0.3, 1e-4, 5e-5, 1e-5])
def test_bucketing_matches_digitize_reference_incl_exact_edges(roll_sigma):
    gs = dict(SYNTHETIC_GS, roll={"mu": 0.2, "sigma": roll_sigma})
    tok = gaussian_grids(gs)
    rng = np.random.default_rng(7)
    actions = rng.normal(0, 0.6, size=(4000, 7))
    actions[:, 3] = 0.2 + rng.normal(0, 4 * roll_sigma, 4000)
    for col, name in ((3, "roll"), (4, "pitch"), (5, "yaw")):  # exact edge values, incl. the outer ones
        edges = tok.edges[name]
        actions[: len(edges), col] = edges
        actions[100 : 100 + len(edges), col] = np.nextafter(edges, -np.inf)
    if roll_sigma == 5e-5:
        assert 1 < tok._lookup_rot.width <= tok._lookup_rot.max_width
    expected = _digitize_reference(tok, actions)
    assert np.array_equal(tok.encode(actions), expected)
    assert np.array_equal(tok.encode(torch.from_numpy(actions)).numpy(), expected)


def test_gripper_threshold_and_clipping():
    tok = SpatialActionTokenizer.uniform(TINY_BINS)
    actions = np.zeros((4, 7))
    actions[:, 6] = [0.4999, 0.5, 7.0, -3.0]
    assert (tok.encode(actions)[:, 2] - 128).tolist() == [0, 1, 1, 0]
    beyond = np.array([[5.0, -9.0, 0.0, 3.0, -3.0, 1.5, 1.0]])
    clipped = np.array([[1.0, -1.0, 0.0, 1.0, -1.0, 1.0, 1.0]])
    assert (tok.encode(beyond) == tok.encode(clipped)).all()


def test_nonfinite_rows_named():
    tok = SpatialActionTokenizer.uniform(TINY_BINS)
    actions = np.zeros((6, 7))
    actions[2, 0] = np.nan
    actions[4, 6] = -np.inf
    with pytest.raises(ValueError, match=r"indices \[2, 4\]"):
        tok.encode(actions)
    with pytest.raises(ValueError, match=r"indices \[2, 4\]"):
        tok.encode(torch.from_numpy(actions))
    with pytest.raises(ValueError, match=r"\[\(0, 2\), \(1, 1\)\]"):
        tok.encode(actions.reshape(2, 3, 7))


def test_leading_shapes_and_types(small_tok):
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(2, 3, 4, 7)).astype(np.float32)
    offsets = small_tok.encode(actions)
    assert offsets.shape == (2, 3, 4, 3) and offsets.dtype == np.int64
    assert small_tok.decode(offsets).shape == (2, 3, 4, 7)
    assert small_tok.encode(actions[0, 0, 0]).shape == (3,)
    assert small_tok.encode(np.zeros((0, 7))).shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        small_tok.encode(np.zeros((3, 6)))
    with pytest.raises(TypeError):
        small_tok.decode(np.zeros((1, 3)))


def test_properties_and_json_roundtrip(small_tok):
    nt, nr = small_tok.num_translation, small_tok.num_rotation
    assert small_tok.slot_ranges == ((0, nt), (nt, nt + nr), (nt + nr, nt + nr + 2))
    assert small_tok.tokens_per_step == 3
    assert small_tok.num_bins["total"] == small_tok.vocab_size
    data = json.loads(json.dumps(small_tok.to_dict()))
    again = SpatialActionTokenizer.from_dict(data)
    assert again == small_tok
    assert "vocab_size=" in repr(small_tok)


def test_cartesian_grid():
    tok = gaussian_grids(SYNTHETIC_GS, SMALL_BINS, use_spherical=False)
    assert tok.translation_names == ("x", "y", "z")
    np.testing.assert_allclose(tok.edges["z"], _independent_edges(-0.2, 0.4, -1, 1, 3), atol=1e-12)
    centres = tok.cell_centres()["translation"]
    assert (
        tok.encode(np.concatenate([centres, np.zeros((len(centres), 4))], 1))[:, 0] == np.arange(len(centres))
    ).all()
    assert SpatialActionTokenizer.from_dict(tok.to_dict()) == tok


# ------------------------------------------------------------------------------------ fitting
def test_fit_gaussians_recovers_parameters():
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0.1, 0.2, size=(20000, 7)), -1, 1)
    gs = fit_gaussians(actions)
    assert set(gs) == {"x", "y", "z", "theta", "phi", "r", "roll", "pitch", "yaw"}
    assert abs(gs["roll"]["mu"] - 0.1) < 0.01 and abs(gs["roll"]["sigma"] - 0.2) < 0.01


def test_fit_gaussians_degenerate_dims_warn_and_give_valid_edges():
    rng = np.random.default_rng(0)
    actions = np.zeros((500, 7))
    actions[:, 0] = rng.normal(0, 0.3, 500)  # only x moves: theta/phi degenerate-ish, rotation fixed
    actions[:, 4] = 0.25  # fixed pitch
    with pytest.warns(RuntimeWarning, match="degenerate"):
        gs = fit_gaussians(actions)
    assert gs["pitch"]["sigma"] == 0.0
    with pytest.warns(RuntimeWarning, match="degenerate"):
        tok = gaussian_grids(gs)
    for edges in tok.edges.values():
        assert np.all(np.isfinite(edges)) and np.all(np.diff(edges) > 0)
    assert np.isfinite(tok.decode(tok.encode(actions))).all()


def test_gaussian_far_outside_range_falls_back():
    gs = dict(SYNTHETIC_GS, roll={"mu": 40.0, "sigma": 0.5}, yaw={"mu": 3.0, "sigma": 0.3})
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        tok = gaussian_grids(gs, SMALL_BINS)
    for name in ("roll", "yaw"):
        assert np.all(np.diff(tok.edges[name]) > 0) and np.isfinite(tok.edges[name]).all()


def test_from_quantiles_equal_mass_and_degenerate():
    rng = np.random.default_rng(0)
    actions = np.clip(rng.normal(0, 0.3, size=(40000, 7)), -1, 1)
    tok = quantile_grids(actions, SMALL_BINS)
    counts = np.bincount((tok.encode(actions)[:, 1] - tok.num_translation) // (6 * 3), minlength=4)
    assert np.allclose(counts / len(actions), 0.25, atol=0.01)
    actions[:, 5] = 0.0
    with pytest.warns(RuntimeWarning):
        tok = quantile_grids(actions, SMALL_BINS)
    assert np.all(np.diff(tok.edges["yaw"]) > 0)


# ------------------------------------------------------------------------------------ adaptation
def _normalised_cell_centres(tok: SpatialActionTokenizer, names: tuple[str, ...]) -> np.ndarray:
    axes = []
    for n in names:
        lo, hi = RANGES[n]
        e = tok.edges[n]
        axes.append(((e[1:] + e[:-1]) / 2 - lo) / (hi - lo))
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), axes


def test_adapt_identity(small_tok):
    emb = torch.randn(small_tok.vocab_size, 16, dtype=torch.float64)
    out = small_tok.adapt_embeddings(small_tok, emb)
    assert out.dtype == emb.dtype and out.shape == emb.shape
    torch.testing.assert_close(out, emb, rtol=0, atol=1e-6)


def test_adapt_reproduces_linear_field_inside_old_hull():
    old = gaussian_grids(SYNTHETIC_GS, SMALL_BINS)
    new_gs = {k: {"mu": v["mu"] * 0.5, "sigma": v["sigma"] * 1.3} for k, v in SYNTHETIC_GS.items()}
    new = gaussian_grids(new_gs, SMALL_BINS)
    rng = np.random.default_rng(3)
    coef_t, coef_r = rng.normal(size=(3, 5)), rng.normal(size=(3, 5))
    old_t, old_axes_t = _normalised_cell_centres(old, ("theta", "phi", "r"))
    old_r, old_axes_r = _normalised_cell_centres(old, ("roll", "pitch", "yaw"))
    emb = np.concatenate([old_t @ coef_t + 1.0, old_r @ coef_r - 2.0, rng.normal(size=(2, 5))]).astype(
        np.float32
    )
    out = old.adapt_embeddings(new, emb)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (new.vocab_size, 5)
    new_t, _ = _normalised_cell_centres(new, ("theta", "phi", "r"))
    new_r, _ = _normalised_cell_centres(new, ("roll", "pitch", "yaw"))
    nt, nr = new.num_translation, new.num_rotation
    checked = 0
    for centres, axes, coef, shift, rows in (
        (new_t, old_axes_t, coef_t, 1.0, slice(0, nt)),
        (new_r, old_axes_r, coef_r, -2.0, slice(nt, nt + nr)),
    ):
        inside = np.all([(centres[:, i] >= a[0]) & (centres[:, i] <= a[-1]) for i, a in enumerate(axes)], 0)
        assert inside.sum() > 0
        checked += inside.sum()
        np.testing.assert_allclose(out[rows][inside], (centres @ coef + shift)[inside], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(out[nt + nr :], emb[-2:])
    assert checked > 20


@needs_fixture
def test_adapt_matches_fixture_corrected_not_buggy(expected, gs_bridge):
    info = _load_json(FIXTURE / "expected.json")["adapt"]
    old = SpatialActionTokenizer.from_bin_policy(info["from_bin_policy"], TINY_BINS)
    assert old == gaussian_grids(gs_bridge, TINY_BINS)
    new = gaussian_grids(_load_json(REFERENCE / info["gs_file"]), TINY_BINS, min_sigma=info["min_sigma"])
    assert new.bin_policy == info["new_bin_policy"]
    before = expected["adapt/spatial_embed_before"]
    out = old.adapt_embeddings(new, torch.from_numpy(before))
    assert out.dtype == torch.float32
    corrected = expected["adapt/corrected_trilinear_ij/spatial_embed_after_f64"]
    np.testing.assert_allclose(out.numpy(), corrected, rtol=0, atol=1e-5)
    assert np.abs(out.numpy() - expected["adapt/official_buggy/spatial_embed_after"]).max() > 1e-2
    actions = np.load(FIXTURE / "inputs" / "action_test_set.npy")
    assert (new.encode(actions) == expected["adapt/token_ids_after"] - FIRST_ACTION_ID).all()


def test_adapt_shape_checks(small_tok):
    with pytest.raises(ValueError, match="vocab_size"):
        small_tok.adapt_embeddings(small_tok, torch.zeros(5, 3))
    bigger = SpatialActionTokenizer.uniform(TINY_BINS)
    out = small_tok.adapt_embeddings(bigger, torch.ones(small_tok.vocab_size, 3, dtype=torch.bfloat16))
    assert out.shape == (130, 3) and out.dtype == torch.bfloat16
    assert torch.all(out == 1)


# ------------------------------------------------------------------------------------ properties
finite_actions = arrays(
    np.float64,
    st.tuples(st.integers(1, 20), st.just(7)),
    elements=st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False),
)
hyp = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,  # reproducible in CI
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@hyp
@given(actions=finite_actions)
def test_property_indices_in_slot_range(small_tok, actions):
    offsets = small_tok.encode(actions)
    for slot, (lo, hi) in enumerate(small_tok.slot_ranges):
        assert np.all((offsets[:, slot] >= lo) & (offsets[:, slot] < hi))
    assert np.array_equal(offsets, small_tok.encode(torch.from_numpy(actions)).numpy())
    assert np.array_equal(offsets, small_tok.encode(np.clip(actions, -1, 1)))


@hyp
@given(
    actions=arrays(
        np.float32, st.tuples(st.integers(1, 30), st.just(7)), elements=st.floats(-1.5, 1.5, width=32)
    )
)
def test_property_torch_equals_numpy(small_tok, actions):
    offsets = small_tok.encode(actions)
    assert np.array_equal(offsets, small_tok.encode(torch.from_numpy(actions)).numpy())
    assert np.array_equal(small_tok.decode(offsets), small_tok.decode(torch.from_numpy(offsets)).numpy())


@hyp
@given(data=st.data())
def test_property_decode_encode_roundtrip(small_tok, data):
    nt, nr = small_tok.num_translation, small_tok.num_rotation
    n = data.draw(st.integers(1, 20))
    trans = data.draw(arrays(np.int64, n, elements=st.integers(0, nt - 1)))
    rot = data.draw(arrays(np.int64, n, elements=st.integers(nt, nt + nr - 1)))
    grip = data.draw(arrays(np.int64, n, elements=st.integers(nt + nr, nt + nr + 1)))
    offsets = np.stack([trans, rot, grip], 1)
    decoded = small_tok.decode(offsets)
    again = small_tok.encode(decoded)
    # translation centres outside the cube get clipped to its surface and may change cell
    inside = _translation_centre_inside_cube(small_tok, trans)
    assert np.array_equal(again[inside], offsets[inside])
    assert np.array_equal(again[:, 1:], offsets[:, 1:])


def _translation_centre_inside_cube(tok: SpatialActionTokenizer, trans: np.ndarray) -> np.ndarray:
    e = tok.edges
    mids = {n: (e[n][1:] + e[n][:-1]) / 2 for n in ("theta", "phi", "r")}
    pb, rb = tok.bins["phi"], tok.bins["r"]
    th, ph, r = mids["theta"][trans // (pb * rb)], mids["phi"][(trans // rb) % pb], mids["r"][trans % rb]
    xyz = np.stack([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)], 1)
    return np.all(np.abs(xyz) <= 1.0, axis=1)


@pytest.mark.parametrize("grid", ["small", "released_synthetic", "released_uniform"])
def test_roundtrip_all_cells_inside_cube(small_tok, grid):
    tok = {
        "small": small_tok,
        "released_synthetic": gaussian_grids(SYNTHETIC_GS),
        "released_uniform": SpatialActionTokenizer.uniform(),
    }[grid]
    nt, nr = tok.num_translation, tok.num_rotation
    trans = np.arange(nt)
    rot = nt + np.arange(nt) % nr
    offsets = np.stack([trans, rot, nt + nr + trans % 2], 1)
    inside = _translation_centre_inside_cube(tok, trans)
    assert inside.sum() > 10
    again = tok.encode(tok.decode(offsets))
    assert np.array_equal(again[inside], offsets[inside])
    assert np.array_equal(again[:, 1:], offsets[:, 1:])


@hyp
@given(
    actions=arrays(np.float64, st.tuples(st.integers(1, 12), st.just(7)), elements=st.floats(-2, 2)),
    bad=st.data(),
)
def test_property_nonfinite_rows_named(small_tok, actions, bad):
    rows = sorted(bad.draw(st.sets(st.integers(0, len(actions) - 1), min_size=1)))
    cols = [bad.draw(st.integers(0, 6)) for _ in rows]
    values = [bad.draw(st.sampled_from([np.nan, np.inf, -np.inf])) for _ in rows]
    actions = actions.copy()
    actions[rows, cols] = values
    with pytest.raises(ValueError, match=re.escape(f"indices {rows}")):
        small_tok.encode(actions)


@hyp
@given(offsets=arrays(np.int64, st.tuples(st.integers(1, 10), st.just(3)), elements=st.integers(-50, 400)))
def test_property_invalid_indices_raise_or_clip(small_tok, offsets):
    low = np.array([r[0] for r in small_tok.slot_ranges])
    high = np.array([r[1] for r in small_tok.slot_ranges])
    invalid = (offsets < low) | (offsets >= high)
    if invalid.any():
        with pytest.raises(ValueError, match="positions"):
            small_tok.decode(offsets)
    clipped = small_tok.decode(np.clip(offsets, low, high - 1))
    assert np.array_equal(small_tok.decode(offsets, on_invalid="clip"), clipped)


# ------------------------------------------------------------------------------------ linear baseline
def test_linear_tokenizer():
    tok = LinearActionTokenizer(256)
    assert tok.slot_ranges == tuple((0, 256) for _ in range(7)) and tok.tokens_per_step == 7
    actions = np.array([[-1.0, 1.0, 0.0, -2.0, 0.999, 0.0039, 1.0], [0.3, -0.3, 0.5, 0.2, -0.1, 0.0, 0.0]])
    idx = tok.encode(actions)
    assert idx.shape == (2, 7) and idx.dtype == np.int64
    assert idx[0, :4].tolist() == [0, 255, 128, 0]
    decoded = tok.decode(idx)
    assert np.all(np.abs(decoded[:, :6] - np.clip(actions[:, :6], -1, 1)) <= 1 / 256 + 1e-12)
    assert decoded[:, 6].tolist() == [1.0, 0.0]
    assert torch.equal(tok.encode(torch.from_numpy(actions)), torch.from_numpy(idx))
    assert LinearActionTokenizer.from_dict(json.loads(json.dumps(tok.to_dict()))) == tok
    with pytest.raises(ValueError, match="positions"):
        tok.decode(np.full((1, 7), 256))
    assert (tok.decode(np.full((1, 7), 999), on_invalid="clip")[0, :6] == 1 - 1 / 256).all()


def test_bench_smoke():
    from spatialvla.bench.bench_tokenizer import run

    result = run(num_actions=2000, repeats=1, embed_dim=8)
    assert set(result["actions_per_s"]) >= {"encode_numpy", "decode_numpy", "encode_torch", "decode_torch"}
    assert result["adapt_table_shape"] == [8194, 8]
