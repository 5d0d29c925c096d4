"""The authors' parity fixture in the repository: within its size budget, and its logits subsets cover
every text position of each call (tests/fixtures/README.md)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FIXTURE_DIR, requires_fixture

BUDGET_BYTES = 8_000_000
NUM_IMAGE_TOKENS = 256


def test_fixtures_fit_the_budget():
    files = [p for p in FIXTURE_DIR.parent.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    assert sum(p.stat().st_size for p in files) <= BUDGET_BYTES


@requires_fixture
@pytest.mark.parametrize(
    "name, prefix", [("expected.npz", "call{k}/"), ("expected_causal.npz", "call{k}/causal/")]
)
@pytest.mark.parametrize("k", [0, 1, 2])
def test_logits_rows_cover_every_text_position(name, prefix, k):
    with np.load(FIXTURE_DIR / "expected.npz") as a, np.load(FIXTURE_DIR / name) as z:
        lengths = {
            "infer": a[f"call{k}/proc_infer/input_ids"].shape[1],
            "train": a[f"call{k}/proc_train/0/input_ids"].shape[1],
        }
        for kind, length in lengths.items():
            key = prefix.format(k=k) + f"{kind}/logits"
            pos, rows = z[key + "_positions"], z[key + "_rows"]
            assert rows.shape == (1, len(pos), 1369)
            assert np.all(np.diff(pos) > 0) and pos.min() >= 0 and pos.max() == length - 1
            assert set(range(NUM_IMAGE_TOKENS, length)) <= set(pos.tolist()), (key, length)
            assert (pos < NUM_IMAGE_TOKENS).sum() >= 2  # some image positions too
