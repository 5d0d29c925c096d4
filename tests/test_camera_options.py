"""``train.data.check_camera_options``: the several-camera option rules shared by the training command line
(``--camera_keys`` & co.) and the LeRobot plugin (``--policy.image_keys`` & co.), each message naming the
options of the front end that calls it."""

from __future__ import annotations

import re

import pytest

from spatialvla.train.data import check_camera_options

FRONT, WRIST = "observation.images.front", "observation.images.wrist"
CAMERAS = [FRONT, WRIST]
DEPTHS = ["observation.depth.front", "observation.depth.wrist"]
INTRINSICS = ["observation.intrinsic.front", "observation.intrinsic.wrist"]
EXTRINSICS = ["observation.extrinsic.front", "observation.extrinsic.wrist"]

#: (camera option, per-camera options, one-camera options) of each front end
SCHEMES = {
    "train": (
        "--camera_keys",
        ("--depth_keys", "--intrinsic_features", "--extrinsic_features"),
        ("--image_key", "--depth_key", "--intrinsic_feature", "--intrinsics_json"),
    ),
    "plugin": (
        "--policy.image_keys",
        ("--policy.depth_keys", "--policy.intrinsic_keys", "--policy.extrinsic_keys"),
        ("--policy.image_key", "--policy.depth_key", "--policy.intrinsic", "--policy.intrinsic_key"),
    ),
}
NEED_K = "one per-frame K feature per camera"


def _check(
    scheme: str, cameras=CAMERAS, depths=None, intrinsics=None, extrinsics=None, single=None, need=False
):
    """``check_camera_options`` with ``scheme``'s option names; ``single``: {index of a one-camera option: value};
    ``need``: several cameras need the intrinsics option."""
    camera_option, per_camera, one_camera = SCHEMES[scheme]
    values = {0: None, 1: None, 2: None, 3: None, **(single or {})}
    check_camera_options(
        camera_option,
        cameras,
        per_camera=dict(zip(per_camera, (depths, intrinsics, extrinsics))),
        one_camera={name: values[i] for i, name in enumerate(one_camera)},
        several_cameras_need={per_camera[1]: NEED_K} if need else None,
    )


@pytest.mark.parametrize("scheme", SCHEMES)
def test_valid_layouts_pass(scheme):
    _check(scheme, cameras=None, single={0: FRONT, 1: DEPTHS[0], 2: INTRINSICS[0]})  # one camera
    _check(scheme, cameras=None)  # nothing given: the dataset's first camera
    _check(scheme, depths=DEPTHS, intrinsics=INTRINSICS, extrinsics=EXTRINSICS, need=True)
    _check(scheme, cameras=[FRONT], need=True)  # one camera needs no per-camera K
    _check(scheme, cameras=("front", WRIST), depths=tuple(DEPTHS))  # tuples; names without the prefix


def _raises(scheme: str, match: str, **kw) -> str:
    with pytest.raises(ValueError, match=match) as err:
        _check(scheme, **kw)
    return str(err.value)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_per_camera_lists_without_the_cameras_name_them_and_the_one_camera_options(scheme):
    camera_option, per_camera, one_camera = SCHEMES[scheme]
    message = _raises(
        scheme, "list one feature per camera", cameras=None, depths=DEPTHS, extrinsics=EXTRINSICS
    )
    assert message.startswith(
        f"{per_camera[0]}, {per_camera[2]} list one feature per camera of {camera_option}"
    )
    assert message.endswith(f"for one camera use {', '.join(one_camera)}")


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("which", [0, 1, 2, 3])
def test_the_cameras_with_a_one_camera_option_name_the_option_to_drop(scheme, which):
    camera_option, per_camera, one_camera = SCHEMES[scheme]
    message = _raises(scheme, "drop the one-camera options", single={which: "x"})
    assert message.startswith(
        f"{camera_option} {CAMERAS} takes its cameras' features as {', '.join(per_camera)}"
    )
    assert message.endswith(f"drop the one-camera options {[one_camera[which]]}")


@pytest.mark.parametrize("scheme", SCHEMES)
def test_no_camera_is_refused(scheme):
    camera_option = SCHEMES[scheme][0]
    _raises(scheme, rf"^{re.escape(camera_option)} is empty: give the image features", cameras=[])


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("which", ["cameras", "depths", "intrinsics", "extrinsics"])
def test_a_feature_named_twice_in_one_list_is_refused(scheme, which):
    camera_option, per_camera, _ = SCHEMES[scheme]
    lists = {"cameras": CAMERAS, "depths": DEPTHS, "intrinsics": INTRINSICS, "extrinsics": EXTRINSICS}
    lists[which] = [lists[which][0]] * 2
    option = (
        camera_option
        if which == "cameras"
        else per_camera[["depths", "intrinsics", "extrinsics"].index(which)]
    )
    _raises(scheme, rf"^{re.escape(option)} names \['{re.escape(lists[which][0])}'\] more than once", **lists)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_two_cameras_of_one_name_are_refused(scheme):
    camera_option = SCHEMES[scheme][0]
    message = _raises(scheme, r"camera names \['front', 'front'\]", cameras=[FRONT, "front"])
    assert (
        message.startswith(f"{camera_option} {[FRONT, 'front']}")
        and "every camera needs its own name" in message
    )


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("which", [0, 1, 2])
def test_a_per_camera_list_needs_one_entry_per_camera(scheme, which):
    camera_option, per_camera, _ = SCHEMES[scheme]
    lists = dict(zip(("depths", "intrinsics", "extrinsics"), (DEPTHS, INTRINSICS, EXTRINSICS)))
    name = list(lists)[which]
    lists[name] = lists[name][:1]
    expected = f"{per_camera[which]} has 1 entries {lists[name]} for the 2 {camera_option} {CAMERAS}: give one per camera"
    _raises(scheme, f"^{re.escape(expected)}", **lists)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_several_cameras_need_what_the_front_end_has_no_default_for(scheme):
    camera_option, per_camera, _ = SCHEMES[scheme]
    expected = f"{camera_option} {CAMERAS}: several cameras need {per_camera[1]} ({NEED_K})"
    _raises(scheme, f"^{re.escape(expected)}$", depths=DEPTHS, need=True)
    _check(scheme, depths=DEPTHS)  # a front end with a default for K (the plugin's dataset features)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("bad", [FRONT, [FRONT, ""], [FRONT, None], 3])
def test_a_list_that_is_not_feature_names_is_refused(scheme, bad):
    camera_option, per_camera, _ = SCHEMES[scheme]
    _raises(
        scheme, rf"^{re.escape(camera_option)} (is a list of|must hold non-empty) feature names", cameras=bad
    )
    _raises(
        scheme,
        rf"^{re.escape(per_camera[2])} (is a list of|must hold non-empty) feature names",
        extrinsics=bad,
    )


@pytest.mark.parametrize("scheme", SCHEMES)
def test_identical_cameras_may_share_one_K_feature_only_where_allowed(scheme):
    camera_option, per_camera, one_camera = SCHEMES[scheme]
    shared_K, depths = [INTRINSICS[0]] * 2, [DEPTHS[0]] * 2
    lists = dict(zip(per_camera, (DEPTHS, shared_K, EXTRINSICS)))
    check_camera_options(
        camera_option, CAMERAS, lists, dict.fromkeys(one_camera), may_repeat=(per_camera[1],)
    )
    with pytest.raises(ValueError, match=rf"^{re.escape(per_camera[0])} names .* more than once"):
        lists[per_camera[0]] = depths  # a depth map is one camera's, whatever may repeat
        check_camera_options(
            camera_option, CAMERAS, lists, dict.fromkeys(one_camera), may_repeat=(per_camera[1],)
        )
