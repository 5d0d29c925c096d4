"""Tests for ego3d.py and depth_zoe.py: analytic geometry, invalid depth, intrinsics helpers, fixture parity,
batch independence of the ZoeDepth head choice, bf16 behaviour, key mapping and the plot."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from spatialvla import ego3d
from spatialvla.depth_zoe import (
    ZOEDEPTH_KEY_MAPPING,
    estimate_depth,
    predict_zoedepth_raw,
    zoedepth_postprocess,
    zoedepth_preprocess,
)
from spatialvla.ego3d import (
    Ego3DPositionEncoding,
    backproject_patches,
    crop_intrinsics,
    plot_depth_and_points,
    random_resized_crop_intrinsics,
    scale_intrinsics,
    validate_intrinsics,
)

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "official_a"
needs_fixture = pytest.mark.usefixtures("fixture_dir")  # conftest: fails naming the path when absent
CALLS = (0, 1, 2)


def make_K(fx=200.0, fy=250.0, cx=111.0, cy=113.0) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)


def sub_centres(n_sub: int, block: int = 7) -> np.ndarray:
    return (np.arange(n_sub) + 0.5) * block


def as_grid(points: torch.Tensor, hp: int, wp: int, reso: int = 2) -> torch.Tensor:
    """(B, hp*wp, 3 reso^2) -> (B, hp*reso, wp*reso, 3) sub-patch image layout."""
    b = points.shape[0]
    g = points.reshape(b, hp, wp, reso, reso, 3).permute(0, 1, 3, 2, 4, 5)
    return g.reshape(b, hp * reso, wp * reso, 3)


# ------------------------------------------------------------------------------------------------
# Analytic geometry
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(224, 224), (112, 168)])
def test_fronto_parallel_plane(hw):
    h, w = hw
    d, K = 1.7, make_K()
    points = backproject_patches(torch.full((2, 1, h, w), d), K)
    assert points.shape == (2, (h // 14) * (w // 14), 12) and points.dtype == torch.float32
    grid = as_grid(points, h // 14, w // 14).double().numpy()
    u, v = sub_centres(w // 7), sub_centres(h // 7)
    fx, fy, cx, cy = 200.0, 250.0, 111.0, 113.0
    np.testing.assert_allclose(grid[..., 2], d, atol=1e-6)
    np.testing.assert_allclose(grid[..., 0], np.broadcast_to((u - cx) * d / fx, grid.shape[:3]), atol=2e-6)
    np.testing.assert_allclose(
        grid[..., 1], np.broadcast_to(((v - cy) * d / fy)[:, None], grid.shape[:3]), atol=2e-6
    )


def test_sub_patch_order_matches_spec():
    """Per patch: sub-row major, then sub-column, each (x, y, z); patches row-major."""
    depth_sub = torch.arange(1, 32 * 32 + 1, dtype=torch.float32).reshape(32, 32) / 100
    depth = depth_sub.repeat_interleave(7, 0).repeat_interleave(7, 1)[None, None]
    z = backproject_patches(depth, make_K())[0, :, 2::3]  # (256, 4)
    patch = 16 + 3  # row 1, column 3
    expected = [depth_sub[2, 6], depth_sub[2, 7], depth_sub[3, 6], depth_sub[3, 7]]
    torch.testing.assert_close(z[patch], torch.stack(expected), rtol=1e-6, atol=0)


def test_tilted_plane_stays_coplanar():
    n = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
    c = 0.8  # plane n . p = c (metres); depths 0.6-1.3 m
    K = make_K(fx=180.0, fy=220.0, cx=100.0, cy=120.0)
    u, v = np.meshgrid(sub_centres(32), sub_centres(32))
    rays = np.stack([(u - 100.0) / 180.0, (v - 120.0) / 220.0, np.ones_like(u)], -1)
    depth_sub = c / (rays @ n)  # depth of the plane at each sub-patch centre
    assert depth_sub.min() > 0
    depth = torch.from_numpy(depth_sub).float().repeat_interleave(7, 0).repeat_interleave(7, 1)[None, None]
    pts = backproject_patches(depth, K).reshape(-1, 3).double().numpy()
    centred = pts - pts.mean(0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]  # independent plane fit
    assert np.abs(centred @ normal).max() <= 1e-6
    assert abs(abs(normal @ n) - 1) < 1e-6


def test_principal_point_shift_shifts_xy():
    depth = torch.rand(1, 1, 224, 224, generator=torch.Generator().manual_seed(0)) * 3 + 0.5
    K0, K1 = make_K(cx=111.0, cy=113.0), make_K(cx=121.0, cy=105.0)
    p0, p1 = backproject_patches(depth, K0), backproject_patches(depth, K1)
    z = p0[..., 2::3]
    torch.testing.assert_close(p1[..., 0::3] - p0[..., 0::3], -10.0 * z / 200.0, atol=2e-6, rtol=0)
    torch.testing.assert_close(p1[..., 1::3] - p0[..., 1::3], 8.0 * z / 250.0, atol=2e-6, rtol=0)
    torch.testing.assert_close(p1[..., 2::3], z, atol=0, rtol=0)


def test_batched_K_and_numpy_K():
    depth = torch.rand(3, 1, 56, 84) + 1
    Ks = torch.stack([make_K(fx=100.0 + 10 * i) for i in range(3)])
    pts = backproject_patches(depth, Ks.numpy())
    for i in range(3):
        torch.testing.assert_close(
            pts[i : i + 1], backproject_patches(depth[i : i + 1], Ks[i]), atol=0, rtol=0
        )


def test_resize_with_scaled_K_gives_same_points():
    """A 448-px fronto-parallel plane area-resized to 224 with scale_intrinsics: identical points."""
    K_448 = make_K(fx=400.0, fy=500.0, cx=222.0, cy=230.0)
    depth_448 = torch.full((1, 1, 448, 448), 2.5)
    pts_448 = backproject_patches(depth_448, K_448, patch_size=28)  # 14-px sub-patches
    K_224 = scale_intrinsics(K_448, (448, 448), (224, 224))
    pts_224 = backproject_patches(F.interpolate(depth_448, size=(224, 224), mode="area"), K_224)
    torch.testing.assert_close(pts_224, pts_448, atol=1e-6, rtol=0)


def test_crop_with_cropped_K_gives_same_points():
    depth = torch.rand(1, 1, 224, 224, generator=torch.Generator().manual_seed(1)) * 2 + 0.5
    K = make_K()
    full = as_grid(backproject_patches(depth, K), 16, 16)
    top, left = 28, 42  # multiples of 14: the crop's patches are patches of the full image
    crop = depth[..., top : top + 112, left : left + 140]
    part = as_grid(backproject_patches(crop, crop_intrinsics(K, top, left)), 8, 10)
    torch.testing.assert_close(
        part, full[:, top // 7 : top // 7 + 16, left // 7 : left // 7 + 20], atol=1e-6, rtol=0
    )


# ------------------------------------------------------------------------------------------------
# Invalid depth
# ------------------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), frac=st.floats(0.0, 0.95), max_depth=st.sampled_from([None, 3.0]))
def test_invalid_pixels_masked_never_nan(seed, frac, max_depth):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 4.0, size=(2, 1, 28, 42)).astype(np.float32)
    bad = rng.random(depth.shape) < frac
    depth[bad] = rng.choice(np.array([0.0, -1.0, np.nan, np.inf, -np.inf, 50.0], dtype=np.float32), bad.sum())
    pts = backproject_patches(torch.from_numpy(depth), make_K(cx=20.0, cy=14.0), max_depth_m=max_depth)
    assert torch.isfinite(pts).all()
    # Reference: masked block mean, else the image's mean valid depth, else 2 m.
    valid = np.isfinite(depth) & (depth > 0) & ((depth <= max_depth) if max_depth else True)
    blocks = lambda a: a[:, 0].reshape(2, 4, 7, 6, 7).transpose(0, 1, 3, 2, 4).reshape(2, 4, 6, 49)  # noqa: E731
    vd, vm = blocks(np.where(valid, depth, 0.0).astype(np.float64)), blocks(valid)
    img_cnt = vm.sum((1, 2, 3))
    img_mean = np.where(img_cnt > 0, vd.sum((1, 2, 3)) / np.maximum(img_cnt, 1), 2.0)
    cnt = vm.sum(-1)
    ref = np.where(cnt > 0, vd.sum(-1) / np.maximum(cnt, 1), img_mean[:, None, None])
    z = as_grid(pts, 2, 3)[..., 2].numpy()
    np.testing.assert_allclose(z, ref, rtol=1e-5)


def test_all_invalid_image_warns_once_and_fills():
    ego3d._warned_empty_images = False
    depth = torch.full((2, 1, 14, 14), float("nan"))
    depth[1] = 1.0
    with pytest.warns(UserWarning, match="no valid pixel"):
        pts = backproject_patches(depth, make_K(cx=7.0, cy=7.0))
    assert torch.isfinite(pts).all()
    assert torch.all(pts[0, :, 2::3] == ego3d.EMPTY_IMAGE_FILL_DEPTH_M)
    assert torch.all(pts[1, :, 2::3] == 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        backproject_patches(depth, make_K(cx=7.0, cy=7.0))  # warned once already


@pytest.mark.parametrize(
    ("shape", "K", "match"),
    [
        ((1, 1, 224, 220), make_K(), "multiples of patch_size=14"),
        ((1, 224, 224), make_K(), r"\(B, 1, H, W\)"),
        ((1, 3, 224, 224), make_K(), r"\(B, 1, H, W\)"),
        ((2, 1, 224, 224), torch.eye(3).expand(3, 3, 3), r"\(B, 3, 3\) with B = 2"),
        ((1, 1, 224, 224), torch.eye(4), r"\(3, 3\)"),
    ],
)
def test_bad_shapes_raise_clear_errors(shape, K, match):
    with pytest.raises(ValueError, match=match):
        backproject_patches(torch.ones(shape), K)


# ------------------------------------------------------------------------------------------------
# Intrinsics helpers
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("to_array", [np.asarray, torch.as_tensor])
def test_intrinsics_helpers_numpy_and_torch(to_array):
    K = to_array(np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]]))
    K224 = scale_intrinsics(K, (480, 640), (224, 224))
    assert type(K224) is type(K)
    np.testing.assert_allclose(
        np.asarray(K224),
        [[600 * 224 / 640, 0, 320 * 224 / 640], [0, 610 * 224 / 480, 240 * 224 / 480], [0, 0, 1]],
    )
    Kc = crop_intrinsics(K, top=10, left=20)
    np.testing.assert_allclose(np.asarray(Kc), [[600, 0, 300], [0, 610, 230], [0, 0, 1]])
    Kr = random_resized_crop_intrinsics(K, (10, 20, 400, 500), (224, 224))
    np.testing.assert_allclose(np.asarray(Kr), np.asarray(scale_intrinsics(Kc, (400, 500), (224, 224))))
    assert np.asarray(K)[0, 2] == 320.0  # inputs untouched
    assert validate_intrinsics(K, 480, 640) is K


def test_validate_intrinsics_errors_and_warning():
    good = make_K().numpy()
    with pytest.raises(ValueError, match="shape"):
        validate_intrinsics(np.eye(2))
    with pytest.raises(ValueError, match="non-finite"):
        validate_intrinsics(np.where(np.eye(3) > 0, np.nan, good))
    with pytest.raises(ValueError, match="fx"):
        validate_intrinsics(good * np.array([[-1, 1, 1], [1, 1, 1], [1, 1, 1]]))
    with pytest.raises(ValueError, match="fy"):
        validate_intrinsics(torch.stack([make_K(), make_K(fy=0.0)]))
    with pytest.raises(ValueError, match="bottom row"):
        validate_intrinsics(good + np.array([[0, 0, 0], [0, 0, 0], [0, 0.5, 0]]))
    with pytest.warns(UserWarning, match="principal point"):
        validate_intrinsics(make_K(cx=500.0), height=224, width=224)


# ------------------------------------------------------------------------------------------------
# Encoding module
# ------------------------------------------------------------------------------------------------


def test_module_layout_and_init():
    torch.manual_seed(0)
    pe = Ego3DPositionEncoding(reso=2, hidden_size=64, n_freqs=8)
    names = {k: tuple(v.shape) for k, v in pe.state_dict().items()}
    assert names == {
        "position_embedding_head.0.weight": (64, 204),
        "position_embedding_head.0.bias": (64,),
        "position_embedding_head.1.weight": (64,),
        "position_embedding_head.1.bias": (64,),
        "position_embedding_head.3.weight": (64, 64),
        "position_embedding_head.3.bias": (64,),
    }
    bound = 0.01 * np.sqrt(6 / (204 + 64))
    w0 = pe.position_embedding_head[0].weight
    assert w0.abs().max() <= bound and w0.abs().max() > 0.8 * bound
    assert torch.all(pe.position_embedding_head[0].bias == 0) and torch.all(
        pe.position_embedding_head[3].bias == 0
    )
    out = pe(torch.rand(3, 256, 12))
    assert out.shape == (3, 256, 64)


def test_frequency_encoding_layout():
    pe = Ego3DPositionEncoding(reso=1, hidden_size=8, n_freqs=3)
    pts = torch.tensor([[[0.5, -1.0, 3.0]]])
    feats = pe.frequency_encoding(pts)[0, 0].reshape(3, 7).double()
    cn = torch.tensor([0.25, -0.5, 0.5], dtype=torch.float64)
    f = 2.0 ** torch.arange(3, dtype=torch.float64)
    expected = torch.cat([cn[:, None], torch.sin(cn[:, None] * f), torch.cos(cn[:, None] * f)], 1)
    torch.testing.assert_close(feats, expected, atol=1e-6, rtol=0)


def test_bf16_points_and_features_equal_float32():
    """bf16 depth / K / module: the geometry and features are still the float32 ones."""
    depth_bf16 = (torch.rand(2, 1, 224, 224, generator=torch.Generator().manual_seed(2)) * 3 + 0.3).bfloat16()
    K = make_K(fx=218.2558, fy=291.0078, cx=111.8253, cy=111.7877)
    pts32 = backproject_patches(depth_bf16.float(), K)
    pts_bf = backproject_patches(depth_bf16, K)
    assert pts_bf.dtype == torch.float32 and torch.equal(pts_bf, pts32)
    # K given as bf16 is rounded by the caller, not by us: same as passing its float32 value.
    torch.testing.assert_close(
        backproject_patches(depth_bf16, K.bfloat16()),
        backproject_patches(depth_bf16.float(), K.bfloat16().float()),
    )
    # A naive bf16 pixel grid would round the centres above 128 (220.5 -> 220).
    assert torch.tensor(220.5).bfloat16().float().item() != 220.5
    pe32 = Ego3DPositionEncoding(2, 64)
    pe16 = Ego3DPositionEncoding(2, 64)
    pe16.load_state_dict(pe32.state_dict())
    pe16 = pe16.bfloat16()
    assert torch.equal(pe16.frequency_encoding(pts32), pe32.frequency_encoding(pts32))
    out16 = pe16(pts32)
    assert out16.dtype == torch.bfloat16
    with torch.no_grad():
        ref = pe32.position_embedding_head(pe32.frequency_encoding(pts32).bfloat16().float())
    torch.testing.assert_close(out16.float(), ref, atol=0.02 * ref.abs().max().item(), rtol=0)


# ------------------------------------------------------------------------------------------------
# Fixture parity
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def expected():
    return np.load(FIXTURE / "expected.npz")


@pytest.fixture(scope="module")
def checkpoint_sd():
    from safetensors.torch import load_file

    return load_file(FIXTURE / "checkpoint" / "model.safetensors")


@pytest.fixture(scope="module")
def loaded_model():
    """The fixture checkpoint through the model's (one) loading path: 4.47 ZoeDepth names mapped on load."""
    from spatialvla.modeling_spatialvla import SpatialVLAForConditionalGeneration

    model, info = SpatialVLAForConditionalGeneration.from_pretrained(
        FIXTURE / "checkpoint", dtype=torch.float32, output_loading_info=True
    )
    return model, info


@pytest.fixture(scope="module")
def zoe_model(loaded_model):
    model, info = loaded_model
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    zoe = model.vision_zoe_model
    assert not zoe.training and not any(p.requires_grad for p in zoe.parameters())  # frozen, eval
    return zoe


def _rename(key: str) -> str:
    """One weight name through ZOEDEPTH_KEY_MAPPING (the regex renames the loader applies, in order)."""
    for pattern, replacement in ZOEDEPTH_KEY_MAPPING.items():
        key = re.sub(pattern, replacement, key)
    return key


def _get(expected, k, name):
    return torch.from_numpy(expected[f"call{k}/{name}"])


@needs_fixture
@pytest.mark.parametrize("k", CALLS)
def test_fixture_points_and_frequency_encoding(expected, k):
    pts = backproject_patches(_get(expected, k, "vision/depth"), _get(expected, k, "vision/intrinsic_used"))
    torch.testing.assert_close(pts, _get(expected, k, "vision/xyz"), atol=1e-5, rtol=0)
    pe = Ego3DPositionEncoding(reso=2, hidden_size=32, n_freqs=8)
    ref_enc = _get(expected, k, "vision/freq_enc_every4")  # every 4th patch is stored (tests/fixtures)
    torch.testing.assert_close(
        pe.frequency_encoding(_get(expected, k, "vision/xyz"))[:, ::4], ref_enc, atol=1e-5, rtol=0
    )
    torch.testing.assert_close(pe.frequency_encoding(pts)[:, ::4], ref_enc, atol=1e-5, rtol=0)  # end to end
    torch.testing.assert_close(
        _get(expected, k, "vision/intrinsic_used"), _get(expected, k, "proc_infer/intrinsic"), atol=0, rtol=0
    )


@needs_fixture
@pytest.mark.parametrize("k", CALLS)
def test_fixture_position_embedding(expected, checkpoint_sd, k):
    prefix = "position_embedding_3d."
    pe = Ego3DPositionEncoding(reso=2, hidden_size=32, n_freqs=8)
    pe.load_state_dict(
        {n[len(prefix) :]: t for n, t in checkpoint_sd.items() if n.startswith(prefix)}, strict=True
    )
    pts = backproject_patches(_get(expected, k, "vision/depth"), _get(expected, k, "vision/intrinsic_used"))
    with torch.no_grad():
        out = pe(pts)
    torch.testing.assert_close(out, _get(expected, k, "vision/pos_embed_3d"), atol=1e-5, rtol=1e-4)


@pytest.fixture(scope="module")
def zoe_images(expected):
    """The fixture's 3 model inputs plus a mirrored copy of call 1 (a second KITTI-voting image)."""
    images = [_get(expected, k, "proc_infer/pixel_values") for k in CALLS]
    return [*images, images[1].flip(-1)]


@pytest.fixture(scope="module")
def zoe_alone(zoe_model, zoe_images):
    """Each image run on its own: (raw 384x384 prediction, domain logits)."""
    return [predict_zoedepth_raw(zoe_model, image, return_domain_logits=True) for image in zoe_images]


@needs_fixture
@pytest.mark.parametrize("k", CALLS)
def test_fixture_zoedepth(expected, zoe_alone, k):
    raw, logits = zoe_alone[k]
    assert raw.shape == (1, 384, 384)  # every 2nd row and column is stored (tests/fixtures)
    torch.testing.assert_close(
        raw[..., ::2, ::2], _get(expected, k, "vision/zoe_predicted_depth_stride2"), rtol=1e-4, atol=0
    )
    torch.testing.assert_close(logits, _get(expected, k, "vision/zoe_domain_logits"), rtol=1e-4, atol=1e-5)
    depth = zoedepth_postprocess(raw, (224, 224))  # = estimate_depth (checked in the batch test)
    assert depth.shape == (1, 1, 224, 224) and depth.dtype == torch.float32
    torch.testing.assert_close(depth, _get(expected, k, "vision/depth"), rtol=1e-4, atol=0)


@needs_fixture
def test_zoedepth_config_and_key_mapping(checkpoint_sd, loaded_model):
    model, _ = loaded_model
    config = model.config.vision_zoe_config  # the 4.47 dict through SpatialVLAConfig (one sanitiser)
    assert [c["name"] for c in config.bin_configurations] == ["nyu", "kitti"]
    assert config.backbone_config.model_type == "beit" and config.backbone_config.hidden_size == 32
    legacy = [k for k in checkpoint_sd if k.startswith("vision_zoe_model.")]
    renamed = {k: _rename(k) for k in legacy}
    assert sum(k != v for k, v in renamed.items()) == 75
    assert all(_rename(v) == v for v in renamed.values())  # idempotent on new names
    zoe_sd = model.base_model.state_dict()  # names below the base model (``base_model_prefix``)
    for old, new in renamed.items():  # every released ZoeDepth tensor landed under its new name
        torch.testing.assert_close(zoe_sd[new], checkpoint_sd[old], rtol=0, atol=0)
    assert {k for k in zoe_sd if k.startswith("vision_zoe_model.")} == set(renamed.values())


@needs_fixture
def test_key_mapping_works_as_from_pretrained_key_mapping(tmp_path, checkpoint_sd, loaded_model):
    from safetensors.torch import save_file
    from transformers import ZoeDepthForDepthEstimation

    loaded_model[0].config.vision_zoe_config.save_pretrained(tmp_path)
    prefix = "vision_zoe_model."
    legacy = {k[len(prefix) :]: v.contiguous() for k, v in checkpoint_sd.items() if k.startswith(prefix)}
    save_file(legacy, tmp_path / "model.safetensors", metadata={"format": "pt"})
    model, info = ZoeDepthForDepthEstimation.from_pretrained(
        tmp_path, key_mapping=ZOEDEPTH_KEY_MAPPING, output_loading_info=True
    )
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    torch.testing.assert_close(
        model.backbone.beit.layers[0].attention.q_proj.weight,
        legacy["backbone.encoder.layer.0.attention.attention.query.weight"],
    )


# ------------------------------------------------------------------------------------------------
# Batch independence
# ------------------------------------------------------------------------------------------------


@needs_fixture
def test_zoedepth_batch_independent_heads(expected, zoe_model, zoe_images, zoe_alone):
    """Mixed NYU/KITTI batch of 4: every image gets its own head and its depth alone."""
    depth_batch, logits = estimate_depth(zoe_model, torch.cat(zoe_images), return_domain_logits=True)
    own = logits.argmax(-1)
    assert own.tolist() == [0, 1, 0, 1]  # nyu, kitti, nyu, kitti: both heads in one batch
    depth_fast = estimate_depth(zoe_model, torch.cat(zoe_images), batch_invariant=False)
    for i, (raw_alone, logits_alone) in enumerate(zoe_alone):
        assert int(logits_alone.argmax()) == int(own[i])
        alone = zoedepth_postprocess(raw_alone)
        torch.testing.assert_close(depth_batch[i : i + 1], alone, rtol=0, atol=1e-6)  # default: exact
        # batched neck/heads: equal up to torch CPU's batch-size-dependent conv rounding (~5e-6 relative)
        torch.testing.assert_close(depth_fast[i : i + 1], alone, rtol=1e-5, atol=1e-6)
    for k in CALLS:  # end to end against the released single-image numbers
        torch.testing.assert_close(
            depth_batch[k : k + 1], _get(expected, k, "vision/depth"), rtol=1e-4, atol=0
        )


@needs_fixture
def test_library_batch_vote_would_change_depth(zoe_model, zoe_images, zoe_alone):
    """The defect we avoid: transformers sums the domain logits over the batch (call 1 is KITTI alone,
    but [call 1, call 2] votes NYU), which changes call 1's depth by metres."""
    pair = torch.cat([zoe_images[1], zoe_images[2]])
    with torch.no_grad():
        library = zoe_model(pixel_values=zoedepth_preprocess(pair))
    assert int(library.domain_logits.sum(0).argmax()) == 0  # the summed vote: NYU for both
    raw_alone_1 = zoe_alone[1][0][0]
    assert (library.predicted_depth[0] - raw_alone_1).abs().max() > 0.5
    torch.testing.assert_close(library.predicted_depth[1:], zoe_alone[2][0], rtol=1e-5, atol=1e-6)
    # (ours on a mixed batch: test_zoedepth_batch_independent_heads)


@needs_fixture
def test_batched_heads_run_once_per_image_with_the_library_numbers(zoe_model, zoe_images):
    """The batched metric head (``batch_invariant=False``) on the mixed NYU/KITTI batch: the classifier runs
    once for the batch and each head only on the images that chose it (one batched pass, no head re-run);
    on images that agree it gives exactly the library's ``metric_head`` numbers."""
    from spatialvla.depth_zoe import _metric_depth_grouped, _zoedepth_feature_maps, _zoedepth_head_inputs

    head = zoe_model.metric_head
    x = zoedepth_preprocess(torch.cat(zoe_images))
    seen: dict[str, list[int]] = {}
    watched = [("classifier", head.patch_transformer), *head.seed_bin_regressors.items()]
    hooks = [
        m.register_forward_hook(lambda _m, a, _o, n=n: seen.setdefault(n, []).append(len(a[0])))
        for n, m in watched
    ]
    with torch.no_grad():
        inputs = _zoedepth_head_inputs(zoe_model, _zoedepth_feature_maps(zoe_model, x), tuple(x.shape[-2:]))
        try:
            depth, logits = _metric_depth_grouped(zoe_model, inputs)
        finally:
            for h in hooks:
                h.remove()
        assert logits.argmax(-1).tolist() == [0, 1, 0, 1]
        assert seen == {"classifier": [4], "nyu": [2], "kitti": [2]}
        for index in ([0, 2], [1, 3]):  # each head group alone: the library's head, bit for bit
            sub = {k: ([t[index] for t in v] if isinstance(v, list) else v[index]) for k, v in inputs.items()}
            assert torch.equal(_metric_depth_grouped(zoe_model, sub)[0], head(**sub)[0])
            torch.testing.assert_close(depth[index], head(**sub)[0], rtol=1e-5, atol=1e-6)


@needs_fixture
@pytest.mark.parametrize("tile_elements", [1 << 10, 3000, 1 << 18])
def test_tiled_head_parts_equal_the_library_modules(zoe_model, monkeypatch, tile_elements):
    """The row-tiled attractor and bin expectation against the library's own modules, bit for bit, on odd
    widths (29, 48 px: tile rows rounded to whole softmax blocks) with a last tile shorter than the others
    and a 2-image batch."""
    from spatialvla import depth_zoe

    monkeypatch.setattr(depth_zoe, "_TILE_ELEMENTS", tile_elements)
    head = zoe_model.metric_head
    gen = torch.Generator().manual_seed(7)
    bins = head.bin_configurations[0]["n_bins"]
    module = head.conditional_log_binomial["nyu"]
    embedding_dim = zoe_model.config.bin_embedding_dim
    c_main, c_cond = module.mlp[0].in_channels - embedding_dim, embedding_dim
    with torch.no_grad():
        for height, width in ((150, 29), (37, 48), (21, 384)):
            main = torch.randn(2, c_main, height, width, generator=gen)
            cond = torch.randn(2, c_cond, height, width, generator=gen)
            centers = torch.rand(2, bins, height, width, generator=gen) * 10
            expected = torch.sum(module(main, cond) * centers, dim=1, keepdim=True)
            assert torch.equal(depth_zoe._expected_depth(module, main, cond, centers), expected)
    attractor = head.attractors["nyu"][-1]
    x = torch.randn(2, embedding_dim, 23, 19, generator=gen)
    prev_bin = torch.rand(2, bins, 11, 9, generator=gen)
    prev_embedding = torch.randn(2, embedding_dim, 11, 9, generator=gen)
    with torch.no_grad():
        library = attractor(x, prev_bin, prev_embedding, interpolate=True)
        ours = depth_zoe._attractor(attractor, x, prev_bin, prev_embedding)
    assert all(torch.equal(a, b) for a, b in zip(ours, library))


def test_ego3d_features_batch_independent():
    gen = torch.Generator().manual_seed(3)
    depth = torch.rand(4, 1, 224, 224, generator=gen) * 4 + 0.2
    depth[2, :, :50, :50] = float("nan")
    Ks = torch.stack([make_K(fx=150.0 + 30 * i, cx=100.0 + 5 * i) for i in range(4)])
    pe = Ego3DPositionEncoding(2, 64)
    with torch.no_grad():
        feats = pe(backproject_patches(depth, Ks))
        for i in range(4):
            alone = pe(backproject_patches(depth[i : i + 1], Ks[i]))
            torch.testing.assert_close(feats[i : i + 1], alone, atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------------
# Plot
# ------------------------------------------------------------------------------------------------


def test_plot_depth_and_points(tmp_path):
    h = w = 224
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    image = torch.stack([xx / w, yy / h, torch.full_like(xx, 0.5, dtype=torch.float32)], 0).float()
    depth = 1.0 + 2.0 * yy.float() / h
    depth[:10, :10] = 0.0  # invalid pixels are skipped
    path = plot_depth_and_points(image, depth, make_K(), tmp_path / "ego3d.png")
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_scale_intrinsics_per_image_sizes_equal_one_call_per_image():
    K = np.stack([np.array([[600.0, 0.0, 320.0], [0.0, 590.0, 240.0], [0.0, 0.0, 1.0]], np.float32)] * 3)
    heights, widths = np.array([480, 240, 224]), np.array([640, 320, 300])
    batched = scale_intrinsics(K, (heights, widths), (224, 224))
    for i in range(3):
        np.testing.assert_array_equal(batched[i], scale_intrinsics(K[i], (heights[i], widths[i]), (224, 224)))
    assert batched.dtype == np.float32
    torch.testing.assert_close(
        scale_intrinsics(torch.from_numpy(K), (heights, widths), (224, 224)), torch.from_numpy(batched)
    )
    with pytest.raises(ValueError, match="positive"):
        scale_intrinsics(K, (heights, widths - 300), (224, 224))
