"""The one home of SpatialVLA's shared conventions: action dimensions, gripper rule, depth limits, token strings.

A ``trust_remote_code`` Hub file with no imports: every other module (Hub files, ``train/``, ``sim/``,
``serve/``) imports these names from here instead of redefining them.

* Actions (docs/DESIGN.md section 4): 7 dimensions per step, end-effector delta translation (m), delta
  rotation (rad, roll / pitch / yaw) and the gripper; the gripper is not normalised, it is binarised with
  ``GRIPPER_OPEN_THRESHOLD`` (``>= 0.5`` is open -> 1.0, else closed -> 0.0).
* Depth (docs/DESIGN.md section 3): metric, in metres; 0 or NaN marks an invalid pixel; more than
  ``MAX_DEPTH_M`` is almost always millimetres passed as metres.
* Crop boxes: ``(top, left, height, width)`` everywhere (torchvision's ``RandomResizedCrop.get_params``
  order ``i, j, h, w``), in pixels or as fractions of the frame, as each function says.
* Prompt tokens (docs/DESIGN.md section 6): ``<image>`` x N, ``<bos>``, the instruction, ``"\\n"``, then in
  training the ``<ACTIONxxxxx>`` tokens and ``<eos>``.
"""

__all__ = [
    "ACTION_DIM",
    "ACTION_DIM_NAMES",
    "ACTION_TOKEN_FORMAT",
    "ACTION_TOKEN_PATTERN",
    "BOS_TOKEN",
    "CROP_BOX_ORDER",
    "DEFAULT_NORMALIZATION_MASK",
    "DEPTH_UNITS",
    "EGO3D_NORM_CENTER_M",
    "EGO3D_NORM_SCALE_M",
    "EOS_TOKEN",
    "GRIPPER_INDEX",
    "GRIPPER_OPEN_THRESHOLD",
    "IGNORE_INDEX",
    "IMAGE_TOKEN",
    "INVALID_DEPTH_M",
    "MAX_DEPTH_M",
    "PAD_TOKEN",
    "ROTATION_NAMES",
    "TRANSLATION_NAMES",
    "UNK_TOKEN",
    "action_token",
    "default_action_mask",
]

# ------------------------------------------------------------------------------------------------ actions
#: names of the 7 action dimensions, in order (translation m, rotation rad, gripper)
ACTION_DIM_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
ACTION_DIM = len(ACTION_DIM_NAMES)
TRANSLATION_NAMES = ACTION_DIM_NAMES[0:3]
ROTATION_NAMES = ACTION_DIM_NAMES[3:6]
#: index of the gripper in an action vector (the last dimension)
GRIPPER_INDEX = 6
#: a gripper value ``>= GRIPPER_OPEN_THRESHOLD`` is open (1.0), below it closed (0.0)
GRIPPER_OPEN_THRESHOLD = 0.5
#: the released statistics' normalisation mask: every dimension but the gripper is normalised
DEFAULT_NORMALIZATION_MASK = (True, True, True, True, True, True, False)


def default_action_mask(action_dim: int = ACTION_DIM) -> list[bool]:
    """Normalisation mask of ``action_dim`` dims: every dim but the last (the gripper) is normalised."""
    return [True] * (int(action_dim) - 1) + [False]


# ------------------------------------------------------------------------------------------------ depth
#: deepest plausible depth (metres); more is almost always millimetres passed as metres
MAX_DEPTH_M = 1000.0
#: the value that marks a pixel without a measurement (NaN marks one too)
INVALID_DEPTH_M = 0.0
#: accepted depth units -> metres per unit
DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}

# Normalisation of the Ego3D points: c_n = (c - centre) / scale, so camera-frame x, y in [-2, 2] m and z in
# [0, 4] m map to [-1, 1] (the released model; a robot-frame model sets its own, config.ego3d_center_m / _scale_m).
EGO3D_NORM_CENTER_M = (0.0, 0.0, 2.0)
EGO3D_NORM_SCALE_M = 2.0

# ------------------------------------------------------------------------------------------------ images
#: the field order of every crop box
CROP_BOX_ORDER = ("top", "left", "height", "width")

# ------------------------------------------------------------------------------------------------ tokens
IMAGE_TOKEN = "<image>"
BOS_TOKEN = "<bos>"
EOS_TOKEN = "<eos>"
PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"
#: the i-th action token is ``ACTION_TOKEN_FORMAT.format(i)`` (``<ACTION00000>`` ..)
ACTION_TOKEN_FORMAT = "<ACTION{:05d}>"
#: regular expression matching any action token
ACTION_TOKEN_PATTERN = r"<ACTION\d{5}>"
#: label of positions the loss ignores (transformers' and torch's cross-entropy default)
IGNORE_INDEX = -100


def action_token(i: int) -> str:
    """Name of the ``i``-th action token, e.g. ``action_token(5) == "<ACTION00005>"``."""
    return ACTION_TOKEN_FORMAT.format(int(i))
