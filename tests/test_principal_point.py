"""One rule for "the principal point lies outside the image": ``ego3d.principal_point_outside``.

The bounds are inclusive, ``[0, W] x [0, H]`` (continuous pixel convention). ``validate_intrinsics`` warns
with it; the processor with several cameras raises with it, naming the sample and the camera.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from spatialvla.action_tokenizer import SpatialActionTokenizer
from spatialvla.ego3d import principal_point_outside, validate_intrinsics
from spatialvla.tiny_tokenizer import TINY_BINS as BINS
from spatialvla.tiny_tokenizer import TINY_STATISTICS as STATS
from spatialvla.tiny_tokenizer import build_tiny_processor

H_PX, W_PX = 48, 64


def _K(cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole K in pixels with fx = fy = 50 and principal point (cx, cy)."""
    return np.array([[50.0, 0.0, cx], [0.0, 50.0, cy], [0.0, 0.0, 1.0]])


#: (cx, cy) on a 48 x 64 (H x W) image -> outside?
CASES = {
    "centre": ((32.0, 24.0), False),
    "corner (0, 0)": ((0.0, 0.0), False),
    "corner (W, H)": ((64.0, 48.0), False),
    "edge x = W": ((64.0, 10.0), False),
    "edge y = H": ((10.0, 48.0), False),
    "left of x = 0": ((-0.5, 24.0), True),
    "right of x = W": ((64.5, 24.0), True),
    "above y = 0": ((32.0, -0.5), True),
    "below y = H": ((32.0, 48.5), True),
    "K of 640 x 480": ((320.0, 240.0), True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_one_matrix_inside_on_the_edge_and_outside(case):
    (cx, cy), want = CASES[case]
    got = principal_point_outside(_K(cx, cy), height=H_PX, width=W_PX)
    assert got.shape == (1,) and got.dtype == bool and bool(got[0]) is want


def test_batch_with_per_matrix_sizes_numpy_and_torch():
    """(B, 3, 3) with one (H, W) per matrix: each K against its own image; torch float32 gives the same."""
    K_b = np.stack([_K(*cxy) for cxy, _ in CASES.values()])
    want = np.array([outside for _, outside in CASES.values()])
    np.testing.assert_array_equal(principal_point_outside(K_b, H_PX, W_PX), want)
    np.testing.assert_array_equal(
        principal_point_outside(torch.tensor(K_b, dtype=torch.float32), H_PX, W_PX), want
    )
    # per-matrix sizes: (64, 48) is inside a 64 x 48 image, outside a 32 x 32 one
    sizes_hw = np.array([[48, 64], [32, 32]])
    K_two = np.stack([_K(64.0, 48.0), _K(64.0, 48.0)])
    assert principal_point_outside(K_two, sizes_hw[:, 0], sizes_hw[:, 1]).tolist() == [False, True]


def test_one_axis_only_and_non_finite_k():
    """None skips that axis; a K with a NaN / inf entry is not flagged (validate_intrinsics names it)."""
    K_b = np.stack([_K(100.0, 24.0), _K(32.0, 100.0)])
    assert principal_point_outside(K_b, height=None, width=W_PX).tolist() == [True, False]
    assert principal_point_outside(K_b, height=H_PX, width=None).tolist() == [False, True]
    assert principal_point_outside(K_b).tolist() == [False, False]
    bad = np.stack([_K(np.inf, 24.0), _K(-5.0, 24.0)])
    bad[1, 0, 0] = np.nan
    assert principal_point_outside(bad, H_PX, W_PX).tolist() == [False, False]


def test_validate_intrinsics_warns_exactly_where_the_rule_says():
    for (cx, cy), outside in CASES.values():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            validate_intrinsics(_K(cx, cy), height=H_PX, width=W_PX)
        assert any("principal point" in str(w.message) for w in caught) is outside, (cx, cy)


@pytest.fixture(scope="module")
def two_camera_processor():
    return build_tiny_processor(SpatialActionTokenizer.uniform(BINS), STATS, camera_names=["front", "wrist"])


def test_processor_with_two_cameras_raises_exactly_where_the_rule_says(two_camera_processor):
    """The edge of the image is inside (the same inclusive bounds as the warning); outside raises naming
    the sample and the camera."""
    image = np.zeros((H_PX, W_PX, 3), np.uint8)
    good = _K(32.0, 24.0)
    for (cx, cy), outside in CASES.values():
        call = dict(images=[[image, image]], text=["push"], intrinsic=[[good, _K(cx, cy)]])
        if not outside:
            assert two_camera_processor(**call)["intrinsic"].shape == (1, 2, 3, 3)
            continue
        with pytest.raises(
            ValueError,
            match=rf"^intrinsic of sample 0, camera 'wrist': principal point \({cx:g}, {cy:g}\) lies outside "
            r"its 64 x 48 image",
        ):
            two_camera_processor(**call)
