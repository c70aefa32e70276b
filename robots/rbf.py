"""robofmu.robots.rbf: the Gaussian RBF network of eq. (3) and the layout of its centres.

S_j(Z) = exp(-||Z - mu_j||^2 / eta^2), j = 1..N.  The paper gives N = 256 and eta = 10 but no
centres.  Default: a lattice with two levels {-1, +1} in each of the 8 dimensions of
Z = [x1, x2, alpha, alpha_dot] (2^8 = 256 = N), the classic layout of the works the paper builds on
(centres spread evenly over [-1, 1]).  Other layouts: a lattice with `levels` per dimension over a
box, or N centres drawn uniformly in a box with a seed, or explicit centres.
"""
from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

from ..codegen.errors import ModelError

LAYOUTS = ("lattice", "random", "explicit")


def lattice_centres(dim: int, levels: int, low, high) -> np.ndarray:
    low = np.broadcast_to(np.asarray(low, dtype=float), (dim,))
    high = np.broadcast_to(np.asarray(high, dtype=float), (dim,))
    axes = [np.linspace(low[i], high[i], levels) for i in range(dim)]
    pts = np.array(list(itertools.product(*axes)))  # levels^dim x dim
    return pts.T.copy()  # dim x N


def random_centres(dim: int, count: int, low, high, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low = np.broadcast_to(np.asarray(low, dtype=float), (dim,))
    high = np.broadcast_to(np.asarray(high, dtype=float), (dim,))
    return (low[:, None] + (high - low)[:, None] * rng.random((dim, count))).copy()


def make_centres(dim: int, spec: dict | None = None) -> np.ndarray:
    """Centres (dim x N) from a layout spec; None gives the paper default (2-level lattice on [-1, 1])."""
    spec = dict(spec or {})
    layout = spec.pop("layout", "lattice")
    if layout not in LAYOUTS:
        raise ModelError("network.layout", layout, f"unknown centre layout; known: {list(LAYOUTS)}")
    low, high = spec.pop("low", -1.0), spec.pop("high", 1.0)
    if np.any(np.asarray(high, dtype=float) < np.asarray(low, dtype=float)):
        raise ModelError("network.high", high, "must be >= network.low")
    if layout == "lattice":
        levels = spec.pop("levels", 2)
        if int(levels) != levels or levels < 1:
            raise ModelError("network.levels", levels, "must be a positive integer")
        if levels**dim > 100000:
            raise ModelError("network.levels", levels, f"{levels}^{dim} centres is too many")
        mu = lattice_centres(dim, int(levels), low, high)
    elif layout == "random":
        count = spec.pop("nodes", 256)
        if int(count) != count or count < 1:
            raise ModelError("network.nodes", count, "must be a positive integer")
        mu = random_centres(dim, int(count), low, high, int(spec.pop("seed", 0)))
    else:
        mu = np.asarray(spec.pop("centres"), dtype=float)
        if mu.ndim != 2 or mu.shape[0] != dim:
            raise ModelError("network.centres", mu.shape, f"must be a {dim} x N array")
    if spec:
        raise ModelError(f"network.{sorted(spec)[0]}", spec[sorted(spec)[0]], f"unknown key for layout '{layout}'")
    if not np.all(np.isfinite(mu)):
        raise ModelError("network.centres", "non-finite", "centres must be finite")
    return mu


def lattice_axes(centres: np.ndarray) -> list[np.ndarray] | None:
    """The per-dimension levels if `centres` is exactly the lattice `lattice_centres` builds (same
    order: the last dimension varies fastest), else None."""
    dim, N = centres.shape
    axes = [np.unique(centres[d]) for d in range(dim)]
    if int(np.prod([a.size for a in axes])) != N:
        return None
    full = np.array(list(itertools.product(*axes))).T
    return axes if np.array_equal(full, centres) else None


def rbf_basis(centres: np.ndarray) -> ca.Function:
    """rbf_basis(Z[dim], eta) -> S[N], S_j = exp(-||Z - mu_j||^2 / eta^2).

    On a lattice (the default layout) the Gaussian separates:
    S_j = prod_d exp(-(Z_d - mu_jd)^2 / eta^2), so S is the Kronecker product of one short vector per
    dimension (2 levels x 8 inputs: 16 exponentials and 496 products instead of 256 exponentials of
    8-term sums).  Other layouts write one node once and map it over the N centres, which keeps the
    generated C a loop over nodes instead of N unrolled copies.
    """
    dim, N = centres.shape
    Z = ca.MX.sym("Z", dim)
    E = ca.MX.sym("eta")
    axes = lattice_axes(centres)
    if axes is not None:
        z = ca.SX.sym("Z", dim)
        eta = ca.SX.sym("eta")
        factors = [ca.exp(-((z[d] - ca.DM(axes[d])) ** 2) / (eta * eta)) for d in range(dim)]
        S = factors[0]
        for f in factors[1:]:
            S = ca.kron(S, f)
        sep = ca.Function("rbf_lattice", [z, eta], [S], ["Z", "eta"], ["S"])
        return ca.Function("rbf_basis", [Z, E], [sep(Z, E)], ["Z", "eta"], ["S"])
    z = ca.SX.sym("Z", dim)
    mu = ca.SX.sym("mu", dim)
    eta = ca.SX.sym("eta")
    d = z - mu
    node = ca.Function("rbf_node", [z, mu, eta], [ca.exp(-ca.dot(d, d) / (eta * eta))], ["Z", "mu", "eta"], ["s"])
    mapped = node.map(N, "serial")  # (Z broadcast, mu[dim x N], eta broadcast) -> s[1 x N]
    S = mapped(Z, ca.DM(centres), E).T
    return ca.Function("rbf_basis", [Z, E], [S], ["Z", "eta"], ["S"])
