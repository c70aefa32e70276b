"""An independently written closed-form model of the 2-link arm (the corrected eqs. 35-38)."""
import numpy as np


def model(q, qd, m1, m2, l1, l2, lc1, lc2, I1, I2, g):
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    M11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2
    M12 = m2 * (lc2**2 + l1 * lc2 * c2) + I2
    M22 = m2 * lc2**2 + I2
    h = m2 * l1 * lc2 * s2
    M = np.array([[M11, M12], [M12, M22]])
    C = np.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0]])
    G = np.array([(m1 * lc1 + m2 * l1) * g * np.cos(q[0]) + m2 * lc2 * g * np.cos(q[0] + q[1]),
                  m2 * lc2 * g * np.cos(q[0] + q[1])])
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    J = np.array([[-(l1 * s1 + l2 * s12), -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])
    return M, C, G, J
