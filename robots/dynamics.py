"""robofmu.robots.dynamics: M(q), C(q, qdot), G(q), J(q) of a planar chain from one Lagrangian core.

Everything derives from the kinematics of the centres of mass: with absolute link angles
theta_i = q_1 + ... + q_i, the centre of mass of link i sits at

    p_ci = sum_{k<i} l_k [cos theta_k, sin theta_k] + l_ci [cos theta_i, sin theta_i],

so the kinetic energy is T = 1/2 qdot^T M(q) qdot with M = sum_i m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i
(Jv_i = d p_ci / dq, Jw_i = [1 .. 1 0 .. 0]) and the potential is P = g sum_i m_i y_ci.  Then

    C_kj = sum_i c_ijk qdot_i,  c_ijk = 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k)   (Christoffel form)
    G = dP/dq,   J = d p_ee / dq (end-effector position Jacobian, 2 x n).

Christoffel form makes Mdot - 2C skew-symmetric (the paper's Property 1).  The arm's numbers are
symbolic inputs `pa = [m, l, lc, I, g]` (see arm.declare_arm), so every Function stays tunable.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca


@dataclass
class ArmFunctions:
    """Named CasADi (SX) Functions of an n-link planar chain; pa = [m(n), l(n), lc(n), I(n), g]."""

    n: int
    mass_matrix: ca.Function  # (q, pa) -> M
    coriolis: ca.Function  # (q, qd, pa) -> C
    gravity: ca.Function  # (q, pa) -> G
    jacobian: ca.Function  # (q, pa) -> J (2 x n)
    ee_position: ca.Function  # (q, pa) -> p_ee (2)
    potential: ca.Function  # (q, pa) -> P
    kinetic: ca.Function  # (q, qd, pa) -> T
    forward_dynamics: ca.Function  # (q, qd, tau, f, pa) -> qdd  from M qdd + C qd + G = tau - J^T f
    mass_solve: ca.Function  # (q, b, pa) -> M(q)^-1 b
    force_dim: int = 2  # size of the end-effector force f (planar: x, y)
    kind: str = "planar"

    @property
    def n_params(self) -> int:
        return int(self.mass_matrix.size1_in(1))


def split_arm_params(pa, n: int):
    return pa[0:n], pa[n : 2 * n], pa[2 * n : 3 * n], pa[3 * n : 4 * n], pa[4 * n]


def build_arm_functions(n: int) -> ArmFunctions:
    """Derive the dynamics of an n-link planar chain once, symbolically."""
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    tau = ca.SX.sym("tau", n)
    f = ca.SX.sym("f", 2)
    pa = ca.SX.sym("pa", 4 * n + 1)
    m, l, lc, inertia, g = split_arm_params(pa, n)

    theta = [ca.sum1(q[: i + 1]) for i in range(n)]
    joint = ca.SX.zeros(2)  # position of joint i (start of link i)
    M = ca.SX.zeros(n, n)
    P = 0
    for i in range(n):
        u_i = ca.vertcat(ca.cos(theta[i]), ca.sin(theta[i]))
        p_ci = joint + lc[i] * u_i
        Jv = ca.jacobian(p_ci, q)
        Jw = ca.horzcat(ca.DM.ones(1, i + 1), ca.DM.zeros(1, n - i - 1))
        M += m[i] * (Jv.T @ Jv) + inertia[i] * (Jw.T @ Jw)
        P += m[i] * g * p_ci[1]
        joint = joint + l[i] * u_i
    p_ee = joint
    M = ca.simplify(M)
    # Christoffel symbols: C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) qd_i
    dM = [ca.jacobian(ca.vec(M), q[i]) for i in range(n)]  # dM/dq_i as n*n column (column-major)
    dM = [ca.reshape(d, n, n) for d in dM]
    C = ca.SX.zeros(n, n)
    for k in range(n):
        for j in range(n):
            acc = 0
            for i in range(n):
                acc += 0.5 * (dM[i][k, j] + dM[j][k, i] - dM[k][i, j]) * qd[i]
            C[k, j] = acc
    G = ca.gradient(P, q)
    J = ca.jacobian(p_ee, q)
    T = 0.5 * ca.dot(qd, M @ qd)
    qdd = ca.solve(M, tau - J.T @ f - C @ qd - G)
    b = ca.SX.sym("b", n)

    return ArmFunctions(
        n=n,
        mass_matrix=ca.Function("mass_matrix", [q, pa], [M], ["q", "pa"], ["M"]),
        coriolis=ca.Function("coriolis", [q, qd, pa], [C], ["q", "qd", "pa"], ["C"]),
        gravity=ca.Function("gravity", [q, pa], [G], ["q", "pa"], ["G"]),
        jacobian=ca.Function("ee_jacobian", [q, pa], [J], ["q", "pa"], ["J"]),
        ee_position=ca.Function("ee_position", [q, pa], [p_ee], ["q", "pa"], ["p"]),
        potential=ca.Function("potential", [q, pa], [P], ["q", "pa"], ["P"]),
        kinetic=ca.Function("kinetic", [q, qd, pa], [T], ["q", "qd", "pa"], ["T"]),
        forward_dynamics=ca.Function("forward_dynamics", [q, qd, tau, f, pa], [qdd], ["q", "qd", "tau", "f", "pa"], ["qdd"]),
        mass_solve=ca.Function("mass_solve", [q, b, pa], [ca.solve(M, b)], ["q", "b", "pa"], ["Minv_b"]),
    )
