"""Stand-in for tinympc's Python API: the calls tinympc_peer.py makes (see README.md)."""

import numpy as np


class _Settings:
    abs_pri_tol = 1e-3
    abs_dua_tol = 1e-3
    max_iter = 1000
    en_state_bound = 1
    en_input_bound = 1


class _Solution:
    u = None
    iter = 0
    solved = 0


class _Solver:
    def __init__(self, A, B, n_inputs):
        self.A, self.B, self.n_inputs = A, B, n_inputs
        self.solution = _Solution()

    def update_settings(self, settings):
        self.settings = settings

    def set_bound_constraints(self, x_min, x_max, u_min, u_max):
        self.u_min, self.u_max = np.array(u_min), np.array(u_max)

    def set_x0(self, x0):
        self.x0 = np.array(x0)

    def solve(self):
        # an answer that depends on x0 and the stage, clipped to the box
        u = -(self.B.T @ self.A @ self.x0)[:, None] * np.arange(1, self.n_inputs + 1)[None, :]
        self.solution.u = np.clip(u, self.u_min, self.u_max)
        self.solution.iter = 3
        self.solution.solved = 1


class TinyMPC:
    rho = 1.0

    def setup(self, A, B, Q, R, N, verbose=False):
        assert Q.shape == (A.shape[0], A.shape[0]) and R.shape == (4, 4)
        self._solver = _Solver(np.asarray(A), np.asarray(B), N - 1)
        self.settings = _Settings()
