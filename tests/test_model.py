"""se23gen.model: parameter validation, control model and plant conventions."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from se23gen import lie
from se23gen.exceptions import ConfigError
from se23gen.model import (
    NX_PLANT,
    QuadrotorParams,
    control_model,
    plant,
    state_parts,
    state_vector,
)


def test_defaults_are_valid_and_frozen():
    p = QuadrotorParams()
    assert p.mass == 1.0 and p.g == 9.81
    assert p.thrust_min < p.hover_thrust < p.thrust_max
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass = 2.0  # type: ignore[misc]
    assert hash(p) == hash(QuadrotorParams())


def test_canonical_json_round_trips():
    p = QuadrotorParams(mass=1.2, drag=(0.1, 0.2, 0.3))
    text = p.to_json()
    assert text == json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"))
    assert QuadrotorParams(**json.loads(text)) == p


def test_diagonal_shorthand():
    p = QuadrotorParams(inertia=(0.01, 0.02, 0.03), drag=(0.1, 0.2, 0.3))
    np.testing.assert_array_equal(p.J, np.diag([0.01, 0.02, 0.03]))
    np.testing.assert_array_equal(p.D, np.diag([0.1, 0.2, 0.3]))


@pytest.mark.parametrize(
    "changes, field, allowed",
    [
        ({"mass": 0.0}, "QuadrotorParams.mass", r"\(0.0, 1000.0\] kg"),
        ({"mass": float("nan")}, "QuadrotorParams.mass", "kg"),
        ({"mass": "heavy"}, "QuadrotorParams.mass", "number"),
        ({"inertia": (0.01, -0.02, 0.03)}, "QuadrotorParams.inertia", "positive definite"),
        ({"inertia": ((1, 2, 0), (0, 1, 0), (0, 0, 1))}, "QuadrotorParams.inertia", "symmetric"),
        ({"inertia": (1.0, 2.0)}, "QuadrotorParams.inertia", "3x3"),
        ({"drag": (-0.1, 0.2, 0.3)}, "QuadrotorParams.drag", ">= 0"),
        ({"drag": ((0.1, 0.1, 0), (0, 0.2, 0), (0, 0, 0.3))}, "QuadrotorParams.drag", "diagonal"),
        ({"rot_drag_F": (-1.0, 0.0, 0.0)}, "QuadrotorParams.rot_drag_F", "semidefinite"),
        ({"thrust_max": 5.0}, "QuadrotorParams.thrust_max", "hover"),
        ({"thrust_min": -1.0}, "QuadrotorParams.thrust_min", r"\[0.0"),
        ({"rate_max": (1.0, 2.0)}, "QuadrotorParams.rate_max", "3 per-axis"),
        ({"rate_max": (1.0, 0.0, 1.0)}, r"QuadrotorParams.rate_max\[1\]", "rad/s"),
        ({"rate_time_constant": 0.0}, "QuadrotorParams.rate_time_constant", "s"),
        ({"g": -9.81}, "QuadrotorParams.g", "m/s"),
    ],
)
def test_invalid_parameters_name_field_and_range(changes, field, allowed):
    with pytest.raises(ConfigError, match=field) as info:
        QuadrotorParams(**changes)
    assert info.value.field.replace("\\", "") == field.replace("\\", "")
    assert re.search(allowed, str(info.value))


def test_replace_revalidates():
    with pytest.raises(ConfigError, match="mass"):
        QuadrotorParams().replace(mass=-1.0)


def test_control_model_conventions():
    """z up, gravity -g e3, thrust along body z, R' = R skew(w) (body rates)."""
    p = QuadrotorParams(drag=(0.0, 0.0, 0.0))
    x = state_vector([0, 0, 1], [0, 0, 0], np.eye(3))
    np.testing.assert_allclose(control_model(x, [p.hover_thrust, 0, 0, 0], p), 0.0, atol=1e-15)
    xd = control_model(x, [0.0, 0, 0, 0], p)
    np.testing.assert_allclose(xd[3:6], [0, 0, -9.81])
    # pitched about body y by +30 deg: thrust tilts towards +x of the world
    R = lie.so3_exp(np.array([0, np.pi / 6, 0]))
    xd = control_model(state_vector([0, 0, 1], [0, 0, 0], R), [10.0, 0, 0, 0], p)
    assert xd[3] > 0
    np.testing.assert_allclose(xd[3:6], 10.0 * R[:, 2] - [0, 0, 9.81], atol=1e-14)
    # body rates: R' = R skew(w), stored row-major
    w = np.array([0.1, -0.2, 0.3])
    xd = control_model(state_vector([0, 0, 1], [0, 0, 0], R), [10.0, *w], p)
    np.testing.assert_allclose(xd[6:15].reshape(3, 3), R @ lie.skew(w), atol=1e-15)


def test_control_model_drag_opposes_body_velocity():
    p = QuadrotorParams()
    R = lie.so3_exp(np.array([0.0, 0.0, 0.7]))
    v = np.array([1.0, 0.5, -0.2])
    xd = control_model(state_vector([0, 0, 1], v, R), [p.hover_thrust, 0, 0, 0], p)
    np.testing.assert_allclose(xd[3:6], -R @ p.D @ R.T @ v / p.mass, atol=1e-14)


def test_plant_rate_loop_is_a_first_order_lag_without_rotational_drag():
    p = QuadrotorParams(rot_drag_F=(0.0, 0.0, 0.0), rate_time_constant=0.03)
    w = np.array([0.2, -0.1, 0.05])
    w_cmd = np.array([1.0, 0.5, -0.3])
    x = np.concatenate([state_vector([0, 0, 1], [0, 0, 0], np.eye(3)), w])
    xd = plant(x, [p.hover_thrust, *w_cmd], p)
    assert xd.shape == (NX_PLANT,)
    np.testing.assert_allclose(xd[15:18], (w_cmd - w) / 0.03, rtol=1e-12)


def test_plant_hover_is_an_equilibrium_and_wind_force_enters():
    p = QuadrotorParams()
    x = np.concatenate([state_vector([0, 0, 1], [0, 0, 0], np.eye(3)), np.zeros(3)])
    np.testing.assert_allclose(plant(x, [p.hover_thrust, 0, 0, 0], p), 0.0, atol=1e-14)
    xd = plant(x, [p.hover_thrust, 0, 0, 0], p, f_ext=[1.0, 0, 0])
    np.testing.assert_allclose(xd[3:6], [1.0 / p.mass, 0, 0], atol=1e-14)


def test_state_layout_row_major():
    R = lie.so3_exp(np.array([0.1, 0.2, 0.3]))
    x = state_vector([1, 2, 3], [4, 5, 6], R)
    np.testing.assert_array_equal(x[6:9], R[0])  # first row of R
    p, v, R2 = state_parts(x)
    np.testing.assert_array_equal(R2, R)
    np.testing.assert_array_equal(p, [1, 2, 3])
