"""Seeded property test (issue 11): random sequences of good and bad inputs into the C and
Python controllers.

For each controller ("A") a seeded sequence of >= 100,000 mixed steps: good steps (a
circle / lemniscate window and a state perturbed from it, up to 0.3 m, 0.3 m/s and
0.3 rad, so that input bounds are active at times) and bad ones drawn from every kind
the controllers must refuse (non-finite or absurd velocities and positions, a state
attitude or a reference attitude that is not a rotation, f_r outside the thrust
limits, a window built for another mass, a bad time, a complex or malformed array).
A twin ("B") of the same controller, fresh at the start, gets only the good steps.
Asserted at every step:

* status: INVALID_INPUT for every bad step; OK (or MAX_ITER) for every good one;
* u finite and within the vehicle's limits, always;
* recovery: after any bad input, the good inputs give A exactly the u that B gives,
  within RECOVERY_STEPS = 0 steps (a refused input leaves no trace in the
  controller: integral, warm start and previous solution are untouched).

Every controller runs 100,000 steps: the C ones (half of them good) in seconds each;
the Python LQR and PID (30 % good) and the Python MPC (5 % good: each good step is
two Clarabel solves) are marked slow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from se23gen import reference, runtime
from se23gen.controllers import make_controller
from se23gen.controllers.base import Status
from se23gen.lie import so3_exp
from se23gen.model import QuadrotorParams

P = QuadrotorParams()
LO = np.array([P.thrust_min, *(-np.array(P.rate_max))])
HI = np.array([P.thrust_max, *P.rate_max])
STEPS = 100_000
RECOVERY_STEPS = 0  # good steps after a bad one before A must equal B again
N_WINDOWS = 1500
DT = 0.002


def _windows(ref, n_stages: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """N_WINDOWS consecutive windows of ``ref`` (one vectorised evaluation)."""
    t = 0.3 + DT * np.arange(N_WINDOWS)
    offs = h * np.arange(n_stages)
    S = ref.stages((t[:, None] + offs[None, :]).reshape(-1))
    return t, np.ascontiguousarray(S.reshape(N_WINDOWS, n_stages, 19))


def _controller(kind: str, ref):
    if kind == "c-mpc":
        return runtime.CMPC("mpc", params=P, dt=DT)
    if kind == "c-mpc-paper":
        return runtime.CMPC("mpc-paper", params=P, dt=DT)
    if kind == "c-lqr":
        return runtime.make_c_controller("lqr", ref, P, dt=DT, duration=4.0)
    return make_controller(kind.removeprefix("py-"), ref, P, dt=DT, duration=4.0)


_NOT_ROTATIONS = (
    [1, 5, 0, 0, 1, 0, 0, 0, 1],  # sheared
    [0] * 9,
    [2, 0, 0, 0, 2, 0, 0, 0, 2],
)


def _rotations(a: np.ndarray) -> np.ndarray:
    """exp of n rotation vectors (n, 3) -> (n, 3, 3), Rodrigues, vectorised."""
    th = np.linalg.norm(a, axis=1)[:, None, None]
    K = np.zeros((a.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    K -= K.transpose(0, 2, 1)
    safe = np.where(th > 1e-12, th, 1.0)
    s = np.where(th > 1e-12, np.sin(th) / safe, 1.0)
    c = np.where(th > 1e-12, (1.0 - np.cos(th)) / safe**2, 0.5)
    return np.eye(3) + s * K + c * (K @ K)


BAD_KINDS = (
    "v_huge",
    "v_nan",
    "v_over_speed_max",
    "p_huge",
    "p_inf",
    "R_not_rotation",
    "R_r_not_rotation",
    "R_r_reflection",
    "f_r_high",
    "f_r_low",
    "f_r_nan",
    "v_r_huge",
    "p_r_huge",
    "window_other_mass",
    "t_bad",
    "complex",
    "state_shape",
    "window_short",
)


def _bad(rng, kind: str, t, x, W, n_stages: int):
    """(t, state, window) of one bad step of ``kind`` (copies; the good arrays untouched)."""
    x = x.copy()
    W = W.copy()
    j = int(rng.integers(n_stages))  # the stage spoiled
    if kind == "v_huge":
        x[3 + rng.integers(3)] = rng.choice([1e308, -1e308, 1e6, -1e6, 1e20])
    elif kind == "v_nan":
        x[3 + rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
    elif kind == "v_over_speed_max":
        x[3:6] = rng.normal(size=3)
        x[3:6] *= rng.uniform(20.5, 1e4) / np.linalg.norm(x[3:6])
    elif kind == "p_huge":
        x[rng.integers(3)] = rng.choice([-1.0, 1.0]) * rng.uniform(101.0, 1e300)
    elif kind == "p_inf":
        x[rng.integers(15)] = rng.choice([np.nan, np.inf])
    elif kind == "R_not_rotation":
        x[6:15] = rng.normal(size=9)
    elif kind == "R_r_not_rotation":
        m = int(rng.integers(4))
        W[j, 6:15] = rng.normal(size=9) if m == 3 else _NOT_ROTATIONS[m]
    elif kind == "R_r_reflection":
        W[j, 12:15] *= -1.0
    elif kind == "f_r_high":
        W[j, 15] = P.thrust_max * rng.uniform(1.001, 1e6)
    elif kind == "f_r_low":
        W[j, 15] = rng.uniform(-1e6, P.thrust_min * 0.999)
    elif kind == "f_r_nan":
        W[j, 15 + rng.integers(4)] = np.nan
    elif kind == "v_r_huge":
        W[j, 3 + rng.integers(3)] = rng.choice([-1.0, 1.0]) * rng.uniform(20.5, 1e300)
    elif kind == "p_r_huge":
        W[j, rng.integers(3)] = rng.choice([-1.0, 1.0]) * rng.uniform(101.0, 1e300)
    elif kind == "window_other_mass":  # a window of a vehicle 40-100 % heavier / lighter
        W[:, 15] = np.clip(W[:, 15] * rng.choice([0.55, 1.5, 2.0]), P.thrust_min, P.thrust_max)
    elif kind == "t_bad":
        t = rng.choice([np.nan, np.inf, -np.inf, None])
    elif kind == "complex":
        return t, x + 1e-9j, W
    elif kind == "state_shape":
        return t, x[: int(rng.integers(0, 15))], W
    elif kind == "window_short":
        return t, x, W[: int(rng.integers(0, n_stages))] if n_stages > 1 else W[:, :10]
    return t, x, W


def _run(kind: str, steps: int, good_fraction: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    ref = [reference.circle(params=P), reference.lemniscate(params=P)][seed % 2]
    A, B = _controller(kind, ref), _controller(kind, ref)
    n_stages, h = A.n_stages, A.window_step
    times, wins = _windows(ref, n_stages, h)
    kinds = [k for k in BAD_KINDS if not (k == "window_other_mass" and n_stages == 1)]
    # pre-drawn perturbations (rows reused cyclically, with a random sign flip)
    M = 4096
    scale = rng.uniform(0.0, 0.3, size=(M, 1))
    dp, dv, da = (scale * rng.normal(size=(M, 3)) for _ in range(3))
    dw = 0.2 * rng.normal(size=(M, 3))
    rot = _rotations(da)
    np.testing.assert_allclose(rot[7], so3_exp(da[7]), atol=1e-12)
    good = rng.random(steps) < good_fraction
    rows = rng.integers(M, size=steps)
    picks = rng.integers(len(kinds), size=steps)
    count = {"good": 0, "bad": 0, "since_bad": 0}
    by_kind = dict.fromkeys(kinds, 0)
    isfinite = math.isfinite
    for k in range(steps):
        i = k % N_WINDOWS
        t, W = float(times[i]), wins[i]
        s = W[0]
        r = rows[k]
        x = np.empty(18)
        x[0:3] = s[0:3] + dp[r]
        x[3:6] = s[3:6] + dv[r]
        x[6:15] = (s[6:15].reshape(3, 3) @ rot[r]).reshape(9)
        x[15:18] = s[16:19] + dw[r]
        if good[k]:
            u, info = A.step(t, x, W)
            u2, info2 = B.step(t, x, W)
            assert info.status in (Status.OK, Status.MAX_ITER), (kind, k, info)
            assert info2.status == info.status, (kind, k)
            if count["since_bad"] >= RECOVERY_STEPS:
                assert np.array_equal(u, u2), (kind, k, u, u2)
            count["good"] += 1
            count["since_bad"] += 1
        else:
            bk = kinds[picks[k]]
            tb, xb, Wb = _bad(rng, bk, t, x, W, n_stages)
            u, info = A.step(tb, xb, Wb)
            assert info.status == Status.INVALID_INPUT, (kind, k, bk, info)
            count["bad"] += 1
            count["since_bad"] = 0
            by_kind[bk] += 1
        f, wx, wy, wz = u.tolist()
        assert isfinite(f + wx + wy + wz), (kind, k, u)
        assert LO[0] <= f <= HI[0] and abs(wx) <= HI[1] and abs(wy) <= HI[2], (kind, k, u)
        assert abs(wz) <= HI[3], (kind, k, u)
    assert count["good"] + count["bad"] == steps
    assert min(by_kind.values()) > 0  # every bad kind was drawn
    if hasattr(A, "xi_int"):
        np.testing.assert_array_equal(A.xi_int, B.xi_int)
    return count


@pytest.mark.slow
@pytest.mark.parametrize("kind, seed", [("c-mpc", 1), ("c-mpc-paper", 2), ("c-lqr", 3)])
def test_random_good_and_bad_inputs_c(kind, seed):
    count = _run(kind, STEPS, good_fraction=0.5, seed=seed)
    assert count["good"] > 0.45 * STEPS and count["bad"] > 0.45 * STEPS


@pytest.mark.slow
@pytest.mark.parametrize("kind, seed", [("py-lqr", 4), ("py-pid", 5)])
def test_random_good_and_bad_inputs_python(kind, seed):
    count = _run(kind, STEPS, good_fraction=0.3, seed=seed)
    assert count["good"] > 0.25 * STEPS and count["bad"] > 0.65 * STEPS


@pytest.mark.slow
def test_random_good_and_bad_inputs_python_mpc():
    """5 % good steps (about 5,000, each two Clarabel solves: A and its twin)."""
    count = _run("py-mpc", STEPS, good_fraction=0.05, seed=6)
    assert count["good"] > 0.04 * STEPS and count["bad"] > 0.93 * STEPS
