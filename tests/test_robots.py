"""ArmSpec: presets, validation (a ValueError naming the field), TOML files and `resolve_arm`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from unn.robots import (
    PRESET_NAMES,
    ArmSpec,
    bar_pose,
    equal_link_arm,
    load_arm,
    preset_arm,
    resolve_arm,
)

VALID = {
    "link_lengths": (0.5, 0.4, 0.3),
    "link_masses": (0.3, 0.2, 0.1),
    "joint_lower": (0.0, -2.0, -2.0),
    "joint_upper": (3.0, 2.0, 2.0),
}


def make(**changes) -> ArmSpec:
    return ArmSpec(**{**VALID, **changes})


def to_toml(arm: ArmSpec) -> str:
    """A TOML text with every field of ``arm`` (repr of a float round-trips exactly)."""

    def value(v):
        if isinstance(v, tuple):
            return "[" + ", ".join(repr(x) for x in v) + "]"
        if isinstance(v, str):
            return f'"{v}"'
        return repr(v)

    keys = (
        "link_lengths",
        "link_masses",
        "joint_lower",
        "joint_upper",
        "max_joint_speed",
        "max_torque",
        "base",
        "name",
    )
    return "\n".join(f"{k} = {value(getattr(arm, k))}" for k in keys) + "\n"


# ---------------------------------------------------------------------------------------- presets
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_preset_has_n_equal_links_and_reach_1_2(name):
    arm = preset_arm(name)
    n = int(name.removeprefix("arm"))
    assert arm.name == name
    assert arm.n_joints == n
    assert arm.link_lengths == pytest.approx((1.2 / n,) * n, abs=1e-12)
    assert arm.reach == pytest.approx(1.2, abs=1e-12)
    assert sum(arm.link_masses) == pytest.approx(1.2, abs=1e-12)
    assert len(set(arm.link_masses)) == 1
    assert arm.joint_lower == pytest.approx((0.0,) + (-2.6,) * (n - 1))
    assert arm.joint_upper == pytest.approx((math.pi,) + (2.6,) * (n - 1))
    assert (arm.max_joint_speed, arm.max_torque, arm.base) == (3.0, 40.0, (0.0, 0.0))


def test_presets_match_equal_link_arm():
    for name in PRESET_NAMES:
        arm, built = preset_arm(name), equal_link_arm(int(name[-1]))
        for key in ("link_lengths", "link_masses", "joint_lower", "joint_upper"):
            assert getattr(arm, key) == pytest.approx(getattr(built, key), abs=1e-12)


def test_unknown_preset_is_rejected():
    with pytest.raises(ValueError, match=r"unknown robot preset 'arm7'.*arm3"):
        preset_arm("arm7")


def test_fingerprint_is_stable_and_distinguishes_arms():
    assert preset_arm("arm3").fingerprint() == preset_arm("arm3").fingerprint()
    prints = {preset_arm(name).fingerprint() for name in PRESET_NAMES}
    assert len(prints) == len(PRESET_NAMES)
    assert make().fingerprint() != make(max_torque=41.0).fingerprint()


# ------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"link_lengths": (), "link_masses": (), "joint_lower": (), "joint_upper": ()}, "link_lengths"),
        ({"link_lengths": (0.5, 0.0, 0.3)}, r"link_lengths\[1\]"),
        ({"link_lengths": (0.5, -0.4, 0.3)}, r"link_lengths\[1\]"),
        ({"link_lengths": (0.5, math.nan, 0.3)}, r"link_lengths\[1\]"),
        ({"link_lengths": (0.5, math.inf, 0.3)}, r"link_lengths\[1\]"),
        ({"link_masses": (0.3, 0.2, 0.0)}, r"link_masses\[2\]"),
        ({"link_masses": (-0.3, 0.2, 0.1)}, r"link_masses\[0\]"),
        ({"link_masses": (0.3, math.nan, 0.1)}, r"link_masses\[1\]"),
        ({"joint_lower": (0.0, 2.0, -2.0)}, r"joint_lower\[1\]"),
        ({"joint_lower": (0.0, -2.0, 2.5)}, r"joint_lower\[2\]"),
        ({"joint_lower": (0.0, -2.0, math.nan)}, "joint_lower/joint_upper"),
        ({"link_masses": (0.3, 0.2)}, "link_masses"),
        ({"joint_lower": (0.0, -2.0, -2.0, -2.0)}, "joint_lower"),
        ({"joint_upper": (3.0,)}, "joint_upper"),
        ({"max_joint_speed": 0.0}, "max_joint_speed"),
        ({"max_joint_speed": math.nan}, "max_joint_speed"),
        ({"max_torque": -1.0}, "max_torque"),
        ({"base": (0.0, 0.0, 0.0)}, "base"),
        ({"base": (0.0, math.inf)}, "base"),
        ({"link_lengths": "0.5"}, "link_lengths"),
        ({"link_lengths": (0.5, "a", 0.3)}, "link_lengths"),
        ({"link_masses": (0.3, True, 0.1)}, "link_masses"),
        ({"name": ""}, "name"),
    ],
)
def test_invalid_spec_raises_value_error_naming_the_field(changes, field):
    with pytest.raises(ValueError, match=rf"ArmSpec\.{field}"):
        make(**changes)


def test_valid_spec_stores_floats():
    arm = make(link_lengths=[1, 2, 3], base=[1, 2])
    assert arm.link_lengths == (1.0, 2.0, 3.0)
    assert all(isinstance(v, float) for v in arm.link_lengths)
    assert arm.base == (1.0, 2.0)
    assert arm.reach == 6.0


@pytest.mark.parametrize("n", [1, 2])
def test_fewer_than_three_joints_warns_but_works(n):
    with pytest.warns(UserWarning, match="cannot follow every instruction"):
        arm = equal_link_arm(n, reach=1.0)
    assert arm.n_joints == n
    # Stretched along x: the bar sits at the reach, perpendicular to the arm.
    np.testing.assert_allclose(bar_pose(arm, np.zeros(n)), [1.0, 0.0, -math.pi / 2], atol=1e-12)


def test_three_joints_do_not_warn(recwarn):
    equal_link_arm(3)
    assert not [w for w in recwarn if issubclass(w.category, UserWarning)]


# ------------------------------------------------------------------------------------------- TOML
def test_toml_round_trip(tmp_path: Path):
    arm = ArmSpec(
        link_lengths=(0.5, 0.35, 0.25, 0.1),
        link_masses=(0.4, 0.3, 0.2, 0.1),
        joint_lower=(0.1, -2.0, -1.5, -1.0),
        joint_upper=(3.0, 2.0, 1.5, 1.0),
        max_joint_speed=2.5,
        max_torque=30.0,
        base=(0.2, -0.1),
        name="custom",
    )
    path = tmp_path / "custom.toml"
    path.write_text(to_toml(arm))
    assert load_arm(path) == arm
    assert load_arm(str(path)).fingerprint() == arm.fingerprint()


def test_toml_name_defaults_to_file_stem(tmp_path: Path):
    path = tmp_path / "my_arm.toml"
    path.write_text(to_toml(make()).replace('name = "arm"\n', ""))
    arm = load_arm(path)
    assert arm.name == "my_arm"
    assert arm.link_lengths == VALID["link_lengths"]
    assert arm.max_joint_speed == 3.0  # the default


def test_toml_unknown_key_is_named(tmp_path: Path):
    path = tmp_path / "bad.toml"
    path.write_text(to_toml(make()) + "colour = 3\n")
    with pytest.raises(ValueError, match=r"bad\.toml.*unknown arm field.*colour"):
        load_arm(path)


def test_toml_missing_key_is_named(tmp_path: Path):
    path = tmp_path / "short.toml"
    path.write_text("link_lengths = [0.5, 0.5, 0.5]\nlink_masses = [1, 1, 1]\njoint_lower = [0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"missing field.*joint_upper"):
        load_arm(path)


def test_toml_invalid_value_names_file_and_field(tmp_path: Path):
    path = tmp_path / "neg.toml"
    path.write_text(to_toml(make(link_lengths=(0.5, 0.4, 0.3))).replace("[0.5, 0.4, 0.3]", "[0.5, -0.4, 0.3]"))
    with pytest.raises(ValueError, match=r"neg\.toml.*ArmSpec\.link_lengths\[1\]"):
        load_arm(path)


def test_invalid_toml_is_a_value_error(tmp_path: Path):
    path = tmp_path / "broken.toml"
    path.write_text("link_lengths = [0.5, 0.5\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_arm(path)


def test_missing_file_is_a_value_error(tmp_path: Path):
    with pytest.raises(ValueError, match="does not exist"):
        load_arm(tmp_path / "nowhere.toml")


# ------------------------------------------------------------------------------------ resolve_arm
def test_resolve_arm_accepts_name_path_and_spec(tmp_path: Path):
    assert resolve_arm("arm4") == preset_arm("arm4")
    spec = make()
    assert resolve_arm(spec) is spec
    path = tmp_path / "mine.toml"
    path.write_text(to_toml(spec))
    assert resolve_arm(path) == spec
    assert resolve_arm(str(path)) == spec


def test_resolve_arm_rejects_unknown_name_and_wrong_type():
    with pytest.raises(ValueError, match="unknown robot preset 'robot9'"):
        resolve_arm("robot9")
    with pytest.raises(TypeError, match="robot must be"):
        resolve_arm(3)


EXAMPLE_ARMS = sorted((Path(__file__).parents[1] / "experiments" / "robots").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLE_ARMS, ids=lambda p: p.stem)
def test_example_arms_outside_the_presets_load_and_pass_the_env_checker(path: Path):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    arm = load_arm(path)
    assert arm.n_joints >= 7 and len(set(arm.link_lengths)) > 1  # what they are there to show
    assert sum(arm.link_lengths) == pytest.approx(1.2)
    env = gym.make("unn/Catcher-v1", robot=str(path))
    check_env(env.unwrapped)
    env.close()
