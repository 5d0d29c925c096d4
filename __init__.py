"""spatialvla: Hugging Face-native SpatialVLA (PaliGemma2 + Ego3D + adaptive action grids).

The public API is re-exported here lazily (``import spatialvla`` stays cheap);
every top-level module also works as a ``trust_remote_code`` file copied into a
checkpoint folder, because they import each other only relatively.
"""

from importlib import import_module

__version__ = "0.1.0"

# public name -> defining submodule
_EXPORTS = {
    "SpatialActionTokenizer": "action_tokenizer",
    "LinearActionTokenizer": "action_tokenizer",
    "ActionTokenLayout": "token_layout",
    "ActionSlotLogitsProcessor": "decoding_spatialvla",
    "backproject_patches": "ego3d",
    "Ego3DPositionEncoding": "ego3d",
    "scale_intrinsics": "ego3d",
    "crop_intrinsics": "ego3d",
    "random_resized_crop_intrinsics": "ego3d",
    "validate_intrinsics": "ego3d",
    "plot_depth_and_points": "ego3d",
    "SpatialVLAConfig": "configuration_spatialvla",
    "SpatialVLAForConditionalGeneration": "modeling_spatialvla",
    "SpatialVLAModel": "modeling_spatialvla",
    "SpatialVLAProcessor": "processing_spatialvla",
    "build_tiny_tokenizer": "tiny_tokenizer",
    "build_tiny_processor": "tiny_tokenizer",
    "save_hub_folder": "hub",
    "SpatialVLAPolicy": "policy",
    "ChunkExecutor": "executor",
    "ensemble_actions": "policy",
    "render_model_card": "hub",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'spatialvla' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
