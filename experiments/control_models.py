"""Models for the control experiments: system identification for the Quanser systems and the WAM,
DeLaN with friction and a torque scale, and fast numpy views of trained DeLaN seeds for the 2 ms loop.

Everything here implements :class:`sim.protocol.DynamicsModel` (numpy, ``[B, n]`` in and out):

- :class:`Q2SysId`: linear-in-parameters model of the Furuta pendulum / cart-pole form
  ``H = [[h0 + h1 s², b c], [b c, d]]``, ``g = [0, k s]`` (``s, c = sin q2, cos q2``), viscous ``D``
  and Coulomb ``F_c tanh(qd / v_eps)^3`` friction; fitted by least squares on filtered emulator data.
- :class:`WamRigidBody`: the 4-DoF Barrett WAM as a Luh-Walker-Paul recursive Newton-Euler model in
  libbarrett's DH convention (the same constants as :mod:`sim.robots`), linear in 10 inertial
  parameters per link ``[m, m c (3), I_O (xx, xy, xz, yy, yz, zz)]`` (``I_O`` about the frame origin,
  in DH frame i) plus viscous and Coulomb friction per joint. With the nominal parameters it is the
  ground truth (checked against Newton in the tests) and a fast plant; fitted by least squares on the
  regressor (columns = inverse dynamics at ``theta = e_k``) it is the WAM's system identification.
- :class:`FrictionDelan`: a :class:`learners.models.structured.StructuredLagrangian` trained in scaled
  torque units ``tau / tau_scale`` (so that H is O(1) for the small Quanser inertias) with learned
  viscous and Coulomb friction per joint (softplus-positive): ``tau = s (H' qdd + c' + g' + f(qd))``.
- :class:`NumpyDelan`: one seed of a (Friction)DeLaN evaluated in numpy with forward-mode Jacobians
  (``dH/dq`` and ``dV/dq`` through the MLP); identical to the torch model to float precision but
  ~50x cheaper per call at B = 1, which keeps a controller step far inside the 2 ms deadline.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from learners.models.base import StackedModel

V_EPS = 0.02  # rad/s or m/s: velocity scale of the smooth Coulomb term tanh(qd / V_EPS)^3


def _coulomb(qd: np.ndarray) -> np.ndarray:
    """Smooth sign(qd) with zero slope at rest: ``tanh(qd / V_EPS)^3``. A plain tanh has slope
    1/V_EPS at qd = 0, which a linearisation at rest (the swing-up's LQR) reads as a huge viscous
    damping of the actuated joint; the cube keeps the Coulomb force out of the linear model."""
    return np.tanh(qd / V_EPS) ** 3


# ---------------------------------------------------------------------------------------------- Q2 sysid


class Q2SysId:
    """``tau = H qdd + c + g + D qd + F_c tanh(qd / v_eps)`` with the Furuta / cart-pole structure.

    ``theta = [h0, h1, b, d, k, D0, D1, Fc0, Fc1]`` (SI units of the joints). Energy
    ``T = 1/2 qd^T H qd``, ``V = -k cos q2`` (pendulum hanging at ``q2 = 0``).
    """

    names = ("h0", "h1", "b", "d", "k", "D0", "D1", "Fc0", "Fc1")

    def __init__(self, theta):
        self.theta = np.asarray(theta, dtype=np.float64)
        self.n_dof = 2

    @staticmethod
    def regressor(q, qd, qdd) -> np.ndarray:
        """``A [B, 2, 9]`` with ``tau = A theta``."""
        q, qd, qdd = (np.asarray(x, dtype=np.float64) for x in (q, qd, qdd))
        s, c = np.sin(q[:, 1]), np.cos(q[:, 1])
        v0, v1, a0, a1 = qd[:, 0], qd[:, 1], qdd[:, 0], qdd[:, 1]
        z = np.zeros_like(s)
        row0 = [a0, s * s * a0 + 2 * s * c * v0 * v1, c * a1 - s * v1 * v1, z, z, v0, z, _coulomb(v0), z]
        row1 = [z, -s * c * v0 * v0, c * a0, a1, s, z, v1, z, _coulomb(v1)]
        return np.stack([np.stack(row0, -1), np.stack(row1, -1)], 1)

    @classmethod
    def fit(cls, arrays: dict, ridge: float = 1e-9) -> Q2SysId:
        """Least squares on ``{q, qd, qdd, tau}``; rows weighted by 1/std of the actuated torque."""
        A = cls.regressor(arrays["q"], arrays["qd"], arrays["qdd"])
        y = np.asarray(arrays["tau"], dtype=np.float64)
        w = 1.0 / max(float(np.std(y[:, 0])), 1e-12)
        A2, y2 = (A * w).reshape(-1, A.shape[-1]), (y * w).reshape(-1)
        col = np.sqrt((A2**2).mean(0)) + 1e-300  # column equilibration
        An = A2 / col
        theta = np.linalg.solve(An.T @ An + ridge * np.eye(An.shape[1]), An.T @ y2) / col
        return cls(theta)

    def _parts(self, q, qd):
        h0, h1, b, d, k, D0, D1, F0, F1 = self.theta.tolist()
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        s, c = np.sin(q[:, 1]), np.cos(q[:, 1])
        H = np.empty((q.shape[0], 2, 2))
        H[:, 0, 0] = h0 + h1 * s * s
        H[:, 0, 1] = H[:, 1, 0] = b * c
        H[:, 1, 1] = d
        v0, v1 = qd[:, 0], qd[:, 1]
        cor = np.stack([2 * h1 * s * c * v0 * v1 - b * s * v1 * v1, -h1 * s * c * v0 * v0], -1)
        grav = np.stack([np.zeros_like(s), k * s], -1)
        fr = np.stack([D0 * v0 + F0 * _coulomb(v0), D1 * v1 + F1 * _coulomb(v1)], -1)
        return H, cor, grav, fr

    def mass_matrix(self, q):
        return self._parts(q, np.zeros_like(np.asarray(q, dtype=np.float64)))[0]

    def coriolis(self, q, qd):
        return self._parts(q, qd)[1]

    def gravity(self, q):
        return self._parts(q, np.zeros_like(np.asarray(q, dtype=np.float64)))[2]

    def inverse(self, q, qd, qdd):
        H, cor, grav, fr = self._parts(q, qd)
        return np.einsum("bij,bj->bi", H, np.asarray(qdd, dtype=np.float64)) + cor + grav + fr

    def forward(self, q, qd, tau):
        H, cor, grav, fr = self._parts(q, qd)
        return np.linalg.solve(H, (np.asarray(tau, dtype=np.float64) - cor - grav - fr)[..., None])[..., 0]

    def energy(self, q, qd):
        H = self.mass_matrix(q)
        qd = np.asarray(qd, dtype=np.float64)
        return 0.5 * np.einsum("bi,bij,bj->b", qd, H, qd), -self.theta[4] * np.cos(np.asarray(q)[:, 1])


# ---------------------------------------------------------------------------------------------- WAM RNEA

WAM_LINK_PARAMS = 10
_Z = np.array([0.0, 0.0, 1.0])


def wam_nominal_theta() -> np.ndarray:
    """Nominal ``theta [48]``: per link ``[m, m c, I_O]`` (parallel-axis shift of libbarrett's COM
    inertia), then 4 viscous (0) and 4 Coulomb (0) coefficients."""
    from sim.robots import WAM_COM, WAM_INERTIA, WAM_MASS

    out = []
    for m, c, ic in zip(WAM_MASS, WAM_COM, WAM_INERTIA, strict=True):
        c = np.asarray(c)
        io = np.asarray(ic) + m * (c @ c * np.eye(3) - np.outer(c, c))
        out += [m, *(m * c), io[0, 0], io[0, 1], io[0, 2], io[1, 1], io[1, 2], io[2, 2]]
    return np.asarray(out + [0.0] * 8)


def _cross(a, b):
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _mv(R, v):
    return np.matmul(R, v[..., None])[..., 0]


def _mtv(R, v):
    return np.matmul(v[..., None, :], R)[..., 0, :]


class WamRigidBody:
    """Batched recursive Newton-Euler model of the 4-DoF WAM (module docstring); ``theta [48]``."""

    def __init__(self, theta=None, gravity: float = 9.81):
        from sim.robots import WAM_DH_A, WAM_DH_ALPHA, WAM_DH_D

        self.theta = wam_nominal_theta() if theta is None else np.asarray(theta, dtype=np.float64)
        self.n_dof = 4
        self.gravity_acc = gravity
        self.alpha = np.asarray(WAM_DH_ALPHA)
        # origin of frame i seen from frame i-1, expressed in frame i: Rx(alpha)^T (a, 0, d)
        self.p_star = np.stack(
            [
                np.array([a, d * math.sin(al), d * math.cos(al)])
                for a, d, al in zip(WAM_DH_A, WAM_DH_D, WAM_DH_ALPHA, strict=True)
            ]
        )

    # -- core --------------------------------------------------------------------------------
    def rnea(self, q, qd, qdd, theta=None, grav=None) -> np.ndarray:
        """Inverse dynamics rows ``[R, 4]``; ``theta [P]`` or ``[R, P]``; ``grav [R]`` 0/1 gravity flag."""
        th = self.theta if theta is None else theta
        th = np.broadcast_to(th, (q.shape[0], th.shape[-1]))
        R_ = q.shape[0]
        g = np.zeros((R_, 3))
        g[:, 2] = self.gravity_acc if grav is None else self.gravity_acc * grav
        w = np.zeros((R_, 3))
        wd = np.zeros((R_, 3))
        a = g  # base acceleration = -gravity
        rots, forces, moments = [], [], []
        for i in range(4):
            cq, sq = np.cos(q[:, i]), np.sin(q[:, i])
            ca, sa = math.cos(self.alpha[i]), math.sin(self.alpha[i])
            Rm = np.empty((R_, 3, 3))  # Rz(q) Rx(alpha): frame i -> frame i-1
            Rm[:, 0, 0], Rm[:, 0, 1], Rm[:, 0, 2] = cq, -sq * ca, sq * sa
            Rm[:, 1, 0], Rm[:, 1, 1], Rm[:, 1, 2] = sq, cq * ca, -cq * sa
            Rm[:, 2, 0], Rm[:, 2, 1], Rm[:, 2, 2] = 0.0, sa, ca
            zq = _Z * qd[:, i : i + 1]
            w_prev = w
            w = _mtv(Rm, w_prev + zq)
            wd = _mtv(Rm, wd + _Z * qdd[:, i : i + 1] + _cross(w_prev, zq))
            ps = self.p_star[i]
            a = _mtv(Rm, a) + _cross(wd, ps) + _cross(w, _cross(w, ps))
            p = th[:, WAM_LINK_PARAMS * i : WAM_LINK_PARAMS * (i + 1)]
            m, mc = p[:, 0:1], p[:, 1:4]
            Io = np.empty((R_, 3, 3))
            Io[:, 0, 0], Io[:, 0, 1], Io[:, 0, 2] = p[:, 4], p[:, 5], p[:, 6]
            Io[:, 1, 0], Io[:, 1, 1], Io[:, 1, 2] = p[:, 5], p[:, 7], p[:, 8]
            Io[:, 2, 0], Io[:, 2, 1], Io[:, 2, 2] = p[:, 6], p[:, 8], p[:, 9]
            F = m * a + _cross(wd, mc) + _cross(w, _cross(w, mc))
            N = _mv(Io, wd) + _cross(w, _mv(Io, w)) + _cross(mc, a)  # about origin i
            rots.append(Rm)
            forces.append(F)
            moments.append(N)
        tau = np.empty((R_, 4))
        f = np.zeros((R_, 3))
        n = np.zeros((R_, 3))
        for i in reversed(range(4)):
            if i < 3:
                f_next, n_next = _mv(rots[i + 1], f), _mv(rots[i + 1], n)
            else:
                f_next, n_next = f, n
            ps = self.p_star[i]
            f = forces[i] + f_next
            n = moments[i] + n_next + _cross(np.broadcast_to(ps, f.shape), f)  # about origin i-1
            tau[:, i] = _mv(rots[i], n)[:, 2]  # n . (R_i^T z) = (R_i n)_z: the joint axis is z of frame i-1
        fr = th[:, 40:44] * qd + th[:, 44:48] * _coulomb(qd)
        return tau + fr

    def regressor(self, q, qd, qdd, chunk: int = 4096) -> np.ndarray:
        """``A [B, 4, 48]`` with ``tau = A theta`` (columns: inverse dynamics at ``theta = e_k``)."""
        q, qd, qdd = (np.asarray(x, dtype=np.float64) for x in (q, qd, qdd))
        P = self.theta.shape[0]
        out = np.empty((q.shape[0], 4, P))
        eye = np.eye(P)
        for s in range(0, q.shape[0], chunk):
            sl = slice(s, s + chunk)
            B = q[sl].shape[0]
            rep = lambda x: np.repeat(x, P, 0)  # noqa: E731
            th = np.tile(eye, (B, 1))
            out[sl] = self.rnea(rep(q[sl]), rep(qd[sl]), rep(qdd[sl]), th).reshape(B, P, 4).transpose(0, 2, 1)
        return out

    @classmethod
    def fit(cls, arrays: dict, ridge: float = 1e-6, prior: np.ndarray | None = None) -> WamRigidBody:
        """Least squares ``theta = theta0 + argmin |A d - (tau - A theta0)|² + ridge |d|²`` (columns
        equilibrated), with ``theta0`` the nominal parameters (the paper's prior) unless ``prior``."""
        model = WamRigidBody()
        th0 = wam_nominal_theta() if prior is None else np.asarray(prior)
        A = model.regressor(arrays["q"], arrays["qd"], arrays["qdd"])
        y = np.asarray(arrays["tau"], dtype=np.float64)
        w = 1.0 / np.maximum(np.std(y, 0), 1e-9)
        A2 = (A * w[None, :, None]).reshape(-1, A.shape[-1])
        r = ((y - A @ th0) * w).reshape(-1)
        col = np.sqrt((A2**2).mean(0)) + 1e-12
        An = A2 / col
        d = np.linalg.solve(An.T @ An + ridge * np.eye(An.shape[1]), An.T @ r) / col
        return cls(th0 + d)

    # -- DynamicsModel -------------------------------------------------------------------------
    def _hb(self, q, qd):
        """H [B,4,4] and the bias c + g + friction [B,4] from one batched RNEA call."""
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        B = q.shape[0]
        qq = np.repeat(q, 5, 0)
        vv = np.zeros((B, 5, 4))
        vv[:, 0] = qd
        aa = np.zeros((B, 5, 4))
        aa[:, 1:] = np.eye(4)
        gf = np.tile(np.array([1.0, 0, 0, 0, 0]), B)
        out = self.rnea(qq, vv.reshape(-1, 4), aa.reshape(-1, 4), grav=gf).reshape(B, 5, 4)
        return out[:, 1:].transpose(0, 2, 1), out[:, 0]

    def mass_matrix(self, q):
        q = np.asarray(q, dtype=np.float64)
        return self._hb(q, np.zeros_like(q))[0]

    def gravity(self, q):
        q = np.asarray(q, dtype=np.float64)
        z = np.zeros_like(q)
        return self.rnea(q, z, z)

    def coriolis(self, q, qd):
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        z = np.zeros_like(q)
        th = self.theta.copy()
        th[40:] = 0.0
        return self.rnea(q, qd, z, th, grav=np.zeros(q.shape[0]))

    def inverse(self, q, qd, qdd):
        return self.rnea(*(np.asarray(x, dtype=np.float64) for x in (q, qd, qdd)))

    def forward(self, q, qd, tau):
        H, b = self._hb(q, qd)
        return np.linalg.solve(H, (np.asarray(tau, dtype=np.float64) - b)[..., None])[..., 0]

    def energy(self, q, qd):
        """T = 1/2 qd^T H qd; V = g (m z_O + (R m c)_z) summed over links (frame-0 z up)."""
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        H = self.mass_matrix(q)
        T = 0.5 * np.einsum("bi,bij,bj->b", qd, H, qd)
        B = q.shape[0]
        Rw = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
        pos = np.zeros((B, 3))
        V = np.zeros(B)
        for i in range(4):
            cq, sq = np.cos(q[:, i]), np.sin(q[:, i])
            ca, sa = math.cos(self.alpha[i]), math.sin(self.alpha[i])
            Rm = np.empty((B, 3, 3))
            Rm[:, 0, 0], Rm[:, 0, 1], Rm[:, 0, 2] = cq, -sq * ca, sq * sa
            Rm[:, 1, 0], Rm[:, 1, 1], Rm[:, 1, 2] = sq, cq * ca, -cq * sa
            Rm[:, 2, 0], Rm[:, 2, 1], Rm[:, 2, 2] = 0.0, sa, ca
            Rw = Rw @ Rm
            pos = pos + _mv(Rw, np.broadcast_to(self.p_star[i], (B, 3)))
            p = self.theta[WAM_LINK_PARAMS * i : WAM_LINK_PARAMS * i + 4]
            V = V + self.gravity_acc * (p[0] * pos[:, 2] + _mv(Rw, np.broadcast_to(p[1:4], (B, 3)))[:, 2])
        return T, V


def _rnea1(links, q, qd, qdd, g: float) -> list[float]:
    """Scalar-Python RNEA for one state (4 links); ``links`` from :meth:`WamFast._links`."""
    w0 = w1 = w2 = 0.0
    e0 = e1 = e2 = 0.0  # angular acceleration
    a0, a1, a2 = 0.0, 0.0, g  # base acceleration = -gravity
    rots, fs, ns = [], [], []
    for i, (ca, sa, p0, p1, p2, m, c0, c1, c2, i00, i01, i02, i11, i12, i22) in enumerate(links):
        cq, sq = math.cos(q[i]), math.sin(q[i])
        v = qd[i]
        # w_prev x (z v) = (w1 v, -w0 v, 0)
        x0, x1, x2 = e0 + w1 * v, e1 - w0 * v, e2 + qdd[i]
        y0, y1, y2 = w0, w1, w2 + v
        # R^T u = (cq u0 + sq u1, -sq ca u0 + cq ca u1 + sa u2, sq sa u0 - cq sa u1 + ca u2)
        w0, w1, w2 = cq * y0 + sq * y1, ca * (cq * y1 - sq * y0) + sa * y2, sa * (sq * y0 - cq * y1) + ca * y2
        e0, e1, e2 = cq * x0 + sq * x1, ca * (cq * x1 - sq * x0) + sa * x2, sa * (sq * x0 - cq * x1) + ca * x2
        b0, b1, b2 = cq * a0 + sq * a1, ca * (cq * a1 - sq * a0) + sa * a2, sa * (sq * a0 - cq * a1) + ca * a2
        # a = R^T a + e x p + w x (w x p)
        u0, u1, u2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0
        a0 = b0 + e1 * p2 - e2 * p1 + w1 * u2 - w2 * u1
        a1 = b1 + e2 * p0 - e0 * p2 + w2 * u0 - w0 * u2
        a2 = b2 + e0 * p1 - e1 * p0 + w0 * u1 - w1 * u0
        # F = m a + e x mc + w x (w x mc)
        u0, u1, u2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0
        F0 = m * a0 + e1 * c2 - e2 * c1 + w1 * u2 - w2 * u1
        F1 = m * a1 + e2 * c0 - e0 * c2 + w2 * u0 - w0 * u2
        F2 = m * a2 + e0 * c1 - e1 * c0 + w0 * u1 - w1 * u0
        # N = I e + w x (I w) + mc x a
        k0, k1, k2 = (
            i00 * w0 + i01 * w1 + i02 * w2,
            i01 * w0 + i11 * w1 + i12 * w2,
            i02 * w0 + i12 * w1 + i22 * w2,
        )
        N0 = i00 * e0 + i01 * e1 + i02 * e2 + w1 * k2 - w2 * k1 + c1 * a2 - c2 * a1
        N1 = i01 * e0 + i11 * e1 + i12 * e2 + w2 * k0 - w0 * k2 + c2 * a0 - c0 * a2
        N2 = i02 * e0 + i12 * e1 + i22 * e2 + w0 * k1 - w1 * k0 + c0 * a1 - c1 * a0
        rots.append((cq, sq, ca, sa))
        fs.append((F0, F1, F2))
        ns.append((N0, N1, N2))
    tau = [0.0] * 4
    f0 = f1 = f2 = n0 = n1 = n2 = 0.0
    for i in range(3, -1, -1):
        if (
            i < 3
        ):  # R_{i+1} f, R_{i+1} n: R u = (cq u0 - sq t, sq u0 + cq t, sa u1 + ca u2), t = ca u1 - sa u2
            cq, sq, ca, sa = rots[i + 1]
            t = ca * f1 - sa * f2
            f0, f1, f2 = cq * f0 - sq * t, sq * f0 + cq * t, sa * f1 + ca * f2
            t = ca * n1 - sa * n2
            n0, n1, n2 = cq * n0 - sq * t, sq * n0 + cq * t, sa * n1 + ca * n2
        p0, p1, p2 = links[i][2], links[i][3], links[i][4]
        F, N = fs[i], ns[i]
        f0, f1, f2 = f0 + F[0], f1 + F[1], f2 + F[2]
        n0 = n0 + N[0] + p1 * f2 - p2 * f1
        n1 = n1 + N[1] + p2 * f0 - p0 * f2
        n2 = n2 + N[2] + p0 * f1 - p1 * f0
        _, _, ca, sa = rots[i]
        tau[i] = sa * n1 + ca * n2  # (R_i n)_z
    return tau


def _rows(*xs):
    return zip(*(np.asarray(x, dtype=np.float64).tolist() for x in xs), strict=True)


def _solve_spd(H, b) -> list[float]:
    """Cholesky solve of a small SPD system (lists)."""
    n = len(b)
    L = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = H[i][j] - sum(L[i][k] * L[j][k] for k in range(j))
            L[i][j] = math.sqrt(s) if i == j else s / L[j][j]
    y = [0.0] * n
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return x


class WamFast(WamRigidBody):
    """:class:`WamRigidBody` with a scalar-Python path for small batches (the 2 ms loop: B = 1).

    Same maths, ~10x cheaper per call at B = 1 than the batched numpy path (which stays in use for
    ``B > SMALL_BATCH`` and for the regressor)."""

    SMALL_BATCH = 8

    def __init__(self, theta=None, gravity: float = 9.81):
        super().__init__(theta, gravity)
        self._links = self._make_links()

    def _make_links(self):
        th = self.theta.tolist()
        out = []
        for i in range(4):
            p = th[WAM_LINK_PARAMS * i : WAM_LINK_PARAMS * (i + 1)]
            out.append((math.cos(self.alpha[i]), math.sin(self.alpha[i]), *self.p_star[i].tolist(), *p))
        return out

    def _fr1(self, qd):
        th = self.theta
        return [th[40 + j] * qd[j] + th[44 + j] * math.tanh(qd[j] / V_EPS) ** 3 for j in range(4)]

    def _small(self, *xs) -> bool:
        return np.asarray(xs[0]).shape[0] <= self.SMALL_BATCH

    def inverse(self, q, qd, qdd):
        if not self._small(q):
            return super().inverse(q, qd, qdd)
        out = []
        for qi, vi, ai in _rows(q, qd, qdd):
            t = _rnea1(self._links, qi, vi, ai, self.gravity_acc)
            f = self._fr1(vi)
            out.append([t[j] + f[j] for j in range(4)])
        return np.array(out)

    def _h1(self, qi):
        z = [0.0] * 4
        cols = [_rnea1(self._links, qi, z, [1.0 if k == j else 0.0 for k in range(4)], 0.0) for j in range(4)]
        return [[cols[j][i] for j in range(4)] for i in range(4)]

    def mass_matrix(self, q):
        if not self._small(q):
            return super().mass_matrix(q)
        return np.array([self._h1(qi) for qi in np.asarray(q, dtype=np.float64).tolist()])

    def forward(self, q, qd, tau):
        if not self._small(q):
            return super().forward(q, qd, tau)
        out = []
        z = [0.0] * 4
        for qi, vi, ti in _rows(q, qd, tau):
            b = _rnea1(self._links, qi, vi, z, self.gravity_acc)
            f = self._fr1(vi)
            out.append(_solve_spd(self._h1(qi), [ti[j] - b[j] - f[j] for j in range(4)]))
        return np.array(out)


# ---------------------------------------------------------------------------------------------- DeLaN


class FrictionDelan(StackedModel):
    """``tau = s (H' qdd + c' + g' + D' qd + F' tanh(qd / v_eps))`` around a structured DeLaN (module doc).

    ``inner``: a :class:`learners.models.structured.StructuredLagrangian` (scaled units);
    ``tau_scale``: s (N m per model unit); ``friction``: learn D', F' (else zero).
    """

    name = "delan-structured"
    coords = "qd"

    def __init__(self, inner, tau_scale: float = 1.0, friction: bool = True):
        super().__init__(inner.n_dof, inner.seeds, inner.dtype)
        self.inner = inner
        self.tau_scale = float(tau_scale)
        self.friction = bool(friction)
        init = torch.full((self.S, self.n_dof), -6.0, dtype=self.dtype)
        self.raw_d = torch.nn.Parameter(init.clone(), requires_grad=self.friction)
        self.raw_f = torch.nn.Parameter(init.clone(), requires_grad=self.friction)

    def friction_coeffs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(D', F') ``[S, n]`` in scaled units (zero without friction)."""
        if not self.friction:
            z = torch.zeros_like(self.raw_d)
            return z, z
        sp = torch.nn.functional.softplus
        return sp(self.raw_d), sp(self.raw_f)

    def _fr(self, qd):
        d, f = self.friction_coeffs()
        return d[:, None, :] * qd + f[:, None, :] * torch.tanh(qd / V_EPS) ** 3

    def inverse_t(self, q, qd, qdd):
        qd = self._t(qd)
        return self.tau_scale * (self.inner.inverse_t(q, qd, qdd) + self._fr(qd))

    def forward_t(self, q, qd, tau):
        qd = self._t(qd)
        return self.inner.forward_t(q, qd, self._t(tau) / self.tau_scale - self._fr(qd))

    def mass_matrix_t(self, q):
        return self.tau_scale * self.inner.mass_matrix_t(q)

    def gravity_t(self, q):
        return self.tau_scale * self.inner.gravity_t(q)

    def coriolis_t(self, q, qd):
        return self.tau_scale * self.inner.coriolis_t(q, qd)

    def energy_t(self, q, qd):
        T, V = self.inner.energy_t(q, qd)
        return self.tau_scale * T, self.tau_scale * V


def _softplus(x):
    return np.logaddexp(x, 0.0)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class NumpyDelan:
    """Seed ``seed_index`` of a :class:`FrictionDelan` (or a bare StructuredLagrangian) in numpy.

    Forward-mode through the MLP: ``h_{k+1} = act(W_k h_k + b_k)``, ``J_{k+1} = act'(.) W_k J_k``
    (``J = dh/dq [B, width, n]``), then ``L``, ``dL/dq_k``, ``H = L L^T + eps I``,
    ``c = sum_k (dH/dq_k qd_k) qd - 1/2 [qd^T dH/dq_k qd]_k``, ``g = dV/dq``.
    """

    def __init__(self, model, seed_index: int = 0):
        fd = model if isinstance(model, FrictionDelan) else None
        inner = fd.inner if fd is not None else model
        ref = inner.ref
        self.spec = spec = ref.spec
        self.n_dof = n = spec.n_dof
        self.scale = fd.tau_scale if fd is not None else 1.0
        if fd is not None:
            d, f = (x[seed_index].detach().double().numpy() for x in fd.friction_coeffs())
        else:
            d = f = np.zeros(n)
        self.fr_d, self.fr_f = d, f
        P = {k: v[seed_index].detach().double().numpy() for k, v in ref.params.items()}
        self.nets = {}
        for net in ("trunk", "lnet", "vnet"):
            if f"{net}_w0" in P:
                self.nets[net] = (
                    [(P[f"{net}_w{k}"], P[f"{net}_b{k}"]) for k in range(spec.depth)],
                    (P[f"{net}_wh"], P[f"{net}_bh"]),
                )
        self.tril = np.tril_indices(n, -1)
        self.m = spec.n_chol
        self._cache = None

    def _mlp(self, net, x, jx):
        layers, (wh, bh) = self.nets[net]
        h, J = x, jx
        tanh = self.spec.activation == "tanh"
        for w, b in layers:
            a = h @ w.T + b
            if tanh:
                h = np.tanh(a)
                da = 1.0 - h * h
            else:
                h = _softplus(a)
                da = _sigmoid(a)
            J = da[:, :, None] * np.matmul(w, J)
        return h @ wh.T + bh, np.matmul(wh, J)

    def _heads(self, q):
        n, spec = self.n_dof, self.spec
        B = q.shape[0]
        x = np.empty((B, spec.n_in))
        jx = np.zeros((B, spec.n_in, n))
        r = 0
        for j, sc in enumerate(spec.sincos):
            if sc:
                s, c = np.sin(q[:, j]), np.cos(q[:, j])
                x[:, r], x[:, r + 1] = s, c
                jx[:, r, j], jx[:, r + 1, j] = c, -s
                r += 2
            else:
                x[:, r] = q[:, j]
                jx[:, r, j] = 1.0
                r += 1
        if "trunk" in self.nets:
            out, dout = self._mlp("trunk", x, jx)
            return out[:, : self.m], dout[:, : self.m], out[:, self.m], dout[:, self.m]
        lo, dlo = self._mlp("lnet", x, jx)
        vo, dvo = self._mlp("vnet", x, jx)
        return lo, dlo, vo[:, 0], dvo[:, 0]

    def _parts(self, q):
        """(H [B,n,n], dH [B,k,i,j] = dH_ij/dq_k, V [B], g = dV/dq [B,n]) in model units.

        The controller calls the model several times per step at one state (a batch of identical rows,
        then the energy): identical rows are evaluated once, and the last state is cached."""
        q = np.asarray(q, dtype=np.float64)
        B = q.shape[0]
        if B > 1 and (q == q[0]).all():
            H, dH, v, dv = self._parts(q[:1])
            return (np.repeat(H, B, 0), np.repeat(dH, B, 0), np.repeat(v, B, 0), np.repeat(dv, B, 0))
        key = q.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        n, spec = self.n_dof, self.spec
        l, dl, v, dv = self._heads(q)
        L = np.zeros((B, n, n))
        dL = np.zeros((B, n, n, n))  # [b, k, i, j] = dL_ij / dq_k
        di = np.arange(n)
        z = l[:, :n] + spec.alpha
        L[:, di, di] = _softplus(z) + spec.eps
        dL[:, :, di, di] = (_sigmoid(z)[:, :, None] * dl[:, :n, :]).transpose(0, 2, 1)
        if n > 1:
            dL[:, :, self.tril[0], self.tril[1]] = dl[:, n:, :].transpose(0, 2, 1)
            L[:, self.tril[0], self.tril[1]] = l[:, n:]
        H = L @ L.transpose(0, 2, 1) + spec.eps * np.eye(n)
        dH = np.matmul(dL, L.transpose(0, 2, 1)[:, None])  # sum_j dL_ij,k L_lj
        dH = dH + dH.transpose(0, 1, 3, 2)
        out = (H, dH, v, dv)
        self._cache = (key, out)
        return out

    def _fr(self, qd):
        return self.fr_d * qd + self.fr_f * _coulomb(qd)

    def _cg(self, q, qd):
        H, dH, v, dv = self._parts(q)
        qd = np.asarray(qd, dtype=np.float64)
        m = np.matmul(dH, qd[:, None, :, None])[..., 0]  # [b, k, i] = (dH/dq_k qd)_i
        c = (qd[:, :, None] * m).sum(1) - 0.5 * (qd[:, None, :] * m).sum(-1)
        return H, c, dv, v

    def mass_matrix(self, q):
        return self.scale * self._parts(q)[0]

    def gravity(self, q):
        return self.scale * self._parts(q)[3]

    def coriolis(self, q, qd):
        return self.scale * self._cg(q, qd)[1]

    def inverse(self, q, qd, qdd):
        H, c, g, _ = self._cg(q, qd)
        qdd, qd = np.asarray(qdd, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        return self.scale * (np.matmul(H, qdd[..., None])[..., 0] + c + g + self._fr(qd))

    def forward(self, q, qd, tau):
        H, c, g, _ = self._cg(q, qd)
        qd = np.asarray(qd, dtype=np.float64)
        rhs = np.asarray(tau, dtype=np.float64) / self.scale - c - g - self._fr(qd)
        return np.linalg.solve(H, rhs[..., None])[..., 0]

    def energy(self, q, qd):
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        H, _, v, _ = self._parts(q)
        return self.scale * 0.5 * (np.matmul(H, qd[..., None])[..., 0] * qd).sum(-1), self.scale * v


# ---------------------------------------------------------------------------------------------- training


def tau_weights(tau: np.ndarray) -> np.ndarray:
    """Per-joint inverse-loss weights ``[n]``: 1/var(tau_j), floored at 1e-2 of the largest variance
    (a passive joint's recorded force is exactly zero; the default floor of 1e-12 would make its
    residual dominate the loss)."""
    var = np.var(np.asarray(tau), axis=0)
    return 1.0 / np.maximum(var, 1e-2 * var.max())


def train_delan(
    system: str,
    train: dict,
    seeds,
    epochs: int,
    *,
    width: int = 64,
    depth: int = 2,
    lr: float = 1e-3,
    batch_size: int = 512,
    friction: bool = True,
    eps: float = 1e-3,
    continuous=None,
    activation: str = "softplus",
    loss: str = "combined",
) -> tuple[FrictionDelan, dict]:
    """Train a :class:`FrictionDelan` (S seeds stacked) with the combined inverse + forward loss.

    The torque scale is ``std(tau_0) / std(qdd_0)`` (the actuated joint's effective inertia), so
    the network's mass matrix is O(1) whatever the robot's size. Returns the model and the history.
    """
    from learners.models.structured import StructuredLagrangian
    from learners.training import Trainer, make_config

    train = {k: np.ascontiguousarray(v) for k, v in train.items()}
    tau, qdd = np.asarray(train["tau"]), np.asarray(train["qdd"])
    n = tau.shape[1]
    scale = float(np.std(tau[:, 0]) / max(np.std(qdd[:, 0]), 1e-12))
    cfg = make_config(
        system,
        model="delan-structured",
        seeds=list(seeds),
        epochs=epochs,
        width=width,
        depth=depth,
        lr=lr,
        batch_size=batch_size,
        eps=eps,
        progress=False,
        activation=activation,
        val_every=0,
        loss=loss,
    )
    inner = StructuredLagrangian(
        n,
        cfg.seeds,
        width=width,
        depth=depth,
        activation=activation,
        continuous=continuous,
        alpha=cfg.alpha,
        eps=eps,
        dtype=cfg.torch_dtype,
    )
    model = FrictionDelan(inner, tau_scale=scale, friction=friction)
    trainer = Trainer(cfg, train, model=model)
    trainer.weights["tau"] = torch.as_tensor(tau_weights(tau), dtype=cfg.torch_dtype)
    hist = trainer.run()
    return model, hist


def train_ffnn(
    system: str,
    train: dict,
    seeds,
    epochs: int,
    *,
    width: int = 64,
    depth: int = 2,
    lr: float = 1e-3,
    batch_size: int = 512,
    continuous=None,
):
    """Train the FF-NN baseline (S seeds stacked); returns the StackedModel and the history."""
    train = {k: np.ascontiguousarray(v) for k, v in train.items()}
    from learners.training import Trainer, make_config

    cfg = make_config(
        system,
        model="ffnn",
        seeds=list(seeds),
        epochs=epochs,
        width=width,
        depth=depth,
        lr=lr,
        batch_size=batch_size,
        progress=False,
        continuous=continuous,
        activation="softplus",
        val_every=0,
    )
    trainer = Trainer(cfg, train)
    trainer.weights["tau"] = torch.as_tensor(tau_weights(train["tau"]), dtype=cfg.torch_dtype)
    hist = trainer.run()
    return trainer.model, hist


def tau_nmse(model, arrays: dict) -> float:
    """Normalised MSE of the inverse model's torque on ``arrays`` (mean over joints of MSE_j / var_j,
    joints with zero variance weighted as in :func:`tau_weights`)."""
    pred = np.asarray(model.inverse(arrays["q"], arrays["qd"], arrays["qdd"]))
    err = (pred - np.asarray(arrays["tau"])) ** 2
    return float((err.mean(0) * tau_weights(arrays["tau"])).mean())
