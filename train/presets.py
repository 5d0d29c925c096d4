"""Small from-scratch model sizes (``--preset``): SpatialVLA's structure at CPU-trainable widths.

Every preset keeps the architecture: a SigLIP vision tower, the Ego3D position encoding (from sensor
depth + K; no ZoeDepth at these sizes), a Gemma2 decoder, adaptive Gaussian grids fitted to the data, 3
tokens per step. Only widths, depths and the image / patch size change.

- ``tiny``: the test size (224 px, patch 14, 256 image tokens, widths 32 / 64, 2 + 2 layers, ~0.3M).
- ``metaworld``: the shipped MetaWorld policy (128 px workspace crop, patch 16 -> 64 image tokens, widths
  96 / 128, 4 + 4 layers, 512 translation cells).

Both keep the released Ego3D sub-patch resolution (``ego3d_patch_reso`` 2: 2 x 2 block-mean depths per
patch); ``pretrain --ego3d_patch_reso`` overrides it for a new model (docs/RESULTS.md: the
r = 8 run, where finer blocks did not lift reach).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["ModelPreset", "PRESETS", "get_preset", "TINY_NUM_BINS", "METAWORLD_NUM_BINS"]


@dataclass(frozen=True)
class ModelPreset:
    """Sizes of a small SpatialVLA (see module docstring)."""

    image_size: int
    patch_size: int
    vision_hidden_size: int
    vision_layers: int
    text_hidden_size: int
    text_layers: int
    #: grid sizes (``train.grids.gaussian_grids(num_bins=...)``)
    num_bins: dict = field(default_factory=dict)
    #: Ego3D sub-patch resolution r: each patch is back-projected at r x r block-mean depths
    #: (``patch_size / r`` pixels per block; the released model's r is 2)
    ego3d_patch_reso: int = 2

    @property
    def num_image_tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_dict(self) -> dict:
        return asdict(self)


TINY_NUM_BINS = {
    "translation": {"theta_bins": 4, "phi_bins": 8, "r_bins": 2},
    "rotation": {"roll_bins": 4, "pitch_bins": 4, "yaw_bins": 4},
    "gripper": 2,
}
# MetaWorld moves only xyz: 512 translation cells (22.5-degree azimuth, 4 speeds), a token-cheap
# rotation grid (the data's rotation is identically 0), and the 2 gripper tokens.
METAWORLD_NUM_BINS = {
    "translation": {"theta_bins": 8, "phi_bins": 16, "r_bins": 4},
    "rotation": {"roll_bins": 2, "pitch_bins": 2, "yaw_bins": 2},
    "gripper": 2,
}

PRESETS: dict[str, ModelPreset] = {
    "tiny": ModelPreset(224, 14, 32, 2, 64, 2, TINY_NUM_BINS),
    "metaworld": ModelPreset(128, 16, 96, 4, 128, 4, METAWORLD_NUM_BINS),
}


def get_preset(name: str) -> ModelPreset:
    """The preset called ``name``; raises with the valid names."""
    if name not in PRESETS:
        raise ValueError(f"unknown --preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}")
    if PRESETS[name].image_size % PRESETS[name].patch_size:
        raise ValueError(f"preset {name!r}: image_size must be a multiple of patch_size")
    if PRESETS[name].patch_size % PRESETS[name].ego3d_patch_reso:
        raise ValueError(f"preset {name!r}: patch_size must be a multiple of ego3d_patch_reso")
    return PRESETS[name]
