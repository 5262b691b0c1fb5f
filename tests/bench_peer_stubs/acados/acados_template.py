"""Stand-in for acados_template: records what the OCP is given (see README.md).

The "solver" rolls the script's discrete model forward with inputs clipped to
each stage's box, and writes ``ocp.json``: the options the script chose, and
the Jacobians of its model at the first stage's parameters (A0, B0), which the
test compares with the bench's own stage model.
"""

import json

import casadi as ca
import numpy as np


class _Fields:
    pass


class AcadosModel(_Fields):
    pass


class AcadosOcp:
    def __init__(self):
        self.dims, self.cost, self.constraints = _Fields(), _Fields(), _Fields()
        self.solver_options = _Fields()
        self.solver_options.qp_solver_iter_max = 50


class AcadosOcpSolver:
    def __init__(self, ocp, json_file=None, verbose=True):
        m, so = ocp.model, ocp.solver_options
        self.N, self.nx = ocp.dims.N, m.x.shape[0]
        self.f = ca.Function("f", [m.x, m.u, m.p], [m.disc_dyn_expr])
        jac = ca.Function(
            "stage_jacobians",
            [m.x, m.u, m.p],
            [ca.jacobian(m.disc_dyn_expr, m.x), ca.jacobian(m.disc_dyn_expr, m.u)],
        )
        A0, B0 = jac(np.zeros(self.nx), np.zeros(4), ocp.parameter_values)
        self.solver_options = {
            "nlp_solver_type": so.nlp_solver_type,
            "qp_solver": so.qp_solver,
            "qp_solver_cond_N": getattr(so, "qp_solver_cond_N", self.N),
            "hessian_approx": so.hessian_approx,
            "integrator_type": so.integrator_type,
            "qp_solver_iter_max": so.qp_solver_iter_max,
        }
        doc = {
            "tf": so.tf,
            "qp_solver": so.qp_solver,
            "qp_solver_cond_N": self.solver_options["qp_solver_cond_N"],
            "model": m.name,
            "nlp_solver_type": so.nlp_solver_type,
            "integrator_type": so.integrator_type,
            "W": np.asarray(ocp.cost.W).tolist(),
            "W_e": np.asarray(ocp.cost.W_e).tolist(),
            "A0": np.asarray(A0).tolist(),
            "B0": np.asarray(B0).tolist(),
        }
        # the state rows and their slack costs, where the script set them
        for part, names in (
            (ocp.constraints, ("idxbx", "lbx", "ubx", "idxbx_e", "lbx_e", "ubx_e", "idxsbx",
                               "idxsbx_e")),
            (ocp.cost, ("zl", "zu", "Zl", "Zu", "zl_e", "zu_e", "Zl_e", "Zu_e")),
        ):  # fmt: skip
            for name in names:
                if hasattr(part, name):
                    doc[name] = np.asarray(getattr(part, name)).tolist()
        with open(json_file, "w") as fh:
            json.dump(doc, fh)
        self.p, self.lbu, self.ubu = [None] * self.N, [None] * self.N, [None] * self.N

    def set(self, k, field, value):
        value = np.asarray(value, float)
        if field == "lbx":
            self.x0 = value
        elif field in ("p", "lbu", "ubu"):
            getattr(self, field)[k] = value

    def reset(self):
        pass

    def solve(self):
        x, self.u = self.x0, []
        for k in range(self.N):
            u = np.clip(-x[:4], self.lbu[k], self.ubu[k])
            self.u.append(u)
            x = np.asarray(self.f(x, u, self.p[k]), float).reshape(-1)
        return 0

    def get_stats(self, name):
        return np.array([1e-5]) if name == "time_tot" else np.array([2, 1])

    def get(self, k, field):
        return self.u[k]
