"""System identification on a robot's kinematic tree: which rigid-body parameters are identified, the
regressor with its friction columns, and the physically consistent parametrisation.

The tree and every rigid-body computation are :mod:`sim`'s (:mod:`sim.kinematic_tree`,
:mod:`sim.rigid_body`: one RNEA, in float64 Warp); a :class:`TreeRegressor` selects the columns of
sim's regressor ``A(q, qd, qdd) theta_sim`` that are fitted and adds one Coulomb column per DoF:

    tau = A_bodies theta_b [+ qdd * armature] [+ qd * viscous] [+ s(qd) * coulomb]

Parameters ``theta [..., P]``: the 10 inertial parameters of every body (Newton's body order; sim's
layout), then, if ``armature``, one reflected inertia per DoF; if ``friction``, one viscous coefficient
per DoF (N m s/rad or N s/m); if ``coulomb``, one Coulomb force per DoF (N m or N) times the smooth sign
``s(qd)`` of :func:`learners.models.actuation.smooth_sign` (shape ``coulomb_sign``, width
``coulomb_v_eps``; the default ``"tanh3"``, ``tanh(qd / 0.02)^3``, has zero slope at rest, so a
linearisation at rest -- the swing-up's LQR -- does not read the Coulomb force as a huge viscous
damping). Blocks left out are zero. theta0: the Newton model's nominal values (float32-accurate),
the system's damping, zero Coulomb force.

The fitted model's numpy view (:class:`TreeSysIdDynamics`, ``SystemIdentification.dynamics(k)``) is
sim's :class:`sim.rigid_body.RigidBodyModel` with the fitted rigid-body parameters plus the Coulomb
term: a controller evaluates it in ~10-15 us per call and state.

Physically consistent parameters (:meth:`TreeRegressor.consistent_theta`): per body the 4x4
pseudo-inertia ``J = [[Sigma, h], [h^T, m]]`` (``Sigma = 1/2 tr(I_o) 1 - I_o``, the second moment of the
mass about the origin) as a scaled log-Cholesky factor, ``J = S L L^T S`` with ``diag(L) = exp(.)``:
J SPD is exactly "m > 0, COM inertia SPD and satisfying the triangle inequalities" (realisable by a
positive density). Armature, viscous and Coulomb coefficients are squares (>= 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from learners.models.actuation import smooth_sign
from sim import rigid_body as rb
from sim.kinematic_tree import PARAMS_PER_BODY, KinematicTree, sym3, tree_from_spec

COULOMB_V_EPS = 0.02  # rad/s or m/s: default width of the Coulomb column's smooth sign
COULOMB_SIGN = "tanh3"  # default shape (zero slope at rest)
_PSEUDO_FLOOR = 1e-10  # relative eigenvalue floor when projecting a nominal pseudo-inertia onto SPD


@dataclass(frozen=True, eq=False)
class TreeRegressor:
    """The sysid description of a :class:`sim.kinematic_tree.KinematicTree` (module docstring): the
    interface :class:`learners.sysid.SystemIdentification` uses (``n_dof``, ``n_params``, ``theta0``,
    ``config()``, ``regressor``, ``inverse_dynamics``, ``potential``, the consistent parametrisation)."""

    tree: KinematicTree
    armature: bool = True
    friction: bool = False
    coulomb: bool = False
    coulomb_v_eps: float = COULOMB_V_EPS
    coulomb_sign: str = COULOMB_SIGN

    def __post_init__(self) -> None:
        smooth_sign(np.zeros(1), self.coulomb_v_eps, self.coulomb_sign)  # a bad width or shape: ConfigError

    # ---- sizes and nominal parameters -------------------------------------------------------
    @property
    def name(self) -> str:
        return self.tree.name

    @property
    def n_dof(self) -> int:
        return self.tree.n_dof

    @property
    def n_bodies(self) -> int:
        return self.tree.n_bodies

    @property
    def blocks(self) -> tuple[str, ...]:
        """The per-DoF blocks after the body parameters, in order."""
        flags = (("armature", self.armature), ("viscous", self.friction), ("coulomb", self.coulomb))
        return tuple(name for name, on in flags if on)

    @property
    def n_params(self) -> int:
        return PARAMS_PER_BODY * self.n_bodies + self.n_dof * len(self.blocks)

    @property
    def theta0(self) -> np.ndarray:
        """Nominal parameters ``[P]``: the tree's bodies, armature and damping; zero Coulomb force."""
        nominal = {
            "armature": self.tree.armature,
            "viscous": self.tree.damping,
            "coulomb": np.zeros(self.n_dof),
        }
        return np.concatenate([self.tree.theta_bodies.reshape(-1), *(nominal[b] for b in self.blocks)])

    def param_names(self) -> list[str]:
        """``[P]`` names: ``body<k>.<m|mc_x|mc_y|mc_z|Ixx|Ixy|Ixz|Iyy|Iyz|Izz>`` (Newton body k), then
        ``<armature|viscous|coulomb><j>`` (DoF j)."""
        body = ("m", "mc_x", "mc_y", "mc_z", "Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")
        names = [f"body{k}.{p}" for k in range(self.n_bodies) for p in body]
        return names + [f"{b}{j}" for b in self.blocks for j in range(self.n_dof)]

    def config(self) -> dict:
        return dict(
            system=self.name,
            armature=self.armature,
            friction=self.friction,
            coulomb=self.coulomb,
            coulomb_v_eps=self.coulomb_v_eps,
            coulomb_sign=self.coulomb_sign,
        )

    def split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """sim's rigid-body parameters ``[..., 10 nb + 2 n]`` (blocks left out are zero) and the
        Coulomb forces ``[..., n]`` of ``theta [..., P]``."""
        theta = np.asarray(theta, dtype=np.float64)
        k, n = PARAMS_PER_BODY * self.n_bodies, self.n_dof
        zero = np.zeros(theta.shape[:-1] + (n,))
        block = {name: theta[..., k + i * n : k + (i + 1) * n] for i, name in enumerate(self.blocks)}
        rigid = np.concatenate([theta[..., :k], block.get("armature", zero), block.get("viscous", zero)], -1)
        return rigid, block.get("coulomb", zero)

    def coulomb_sign_of(self, qd: np.ndarray) -> np.ndarray:
        """The Coulomb column ``s(qd)`` (same shape as qd)."""
        return smooth_sign(np.asarray(qd, dtype=np.float64), self.coulomb_v_eps, self.coulomb_sign)

    # ---- regressor and dynamics ----------------------------------------------------------------
    def regressor(self, q, qd, qdd) -> np.ndarray:
        """``A(q, qd, qdd) [B, n, P]`` with ``tau = A theta``: sim's columns of the identified blocks
        and the Coulomb columns ``diag(s(qd))``."""
        q, qd, qdd = (np.asarray(x, dtype=np.float64) for x in (q, qd, qdd))
        A_sim = rb.regressor(self.tree, q, qd, qdd)
        k, n = PARAMS_PER_BODY * self.n_bodies, self.n_dof
        sim_block = {"armature": slice(k, k + n), "viscous": slice(k + n, k + 2 * n)}
        parts = [A_sim[..., :k]]
        for name in self.blocks:
            if name == "coulomb":
                parts.append(np.eye(n) * self.coulomb_sign_of(qd)[:, None, :])
            else:
                parts.append(A_sim[..., sim_block[name]])
        return np.concatenate(parts, -1)

    def _flat(self, theta, *xs) -> tuple[np.ndarray, list[np.ndarray], tuple[int, ...]]:
        """theta ``[..., P]`` and states ``[..., n]`` broadcast and flattened to ``[N, P]``, ``[N, n]``."""
        theta = _np(theta)
        xs = [_np(x) for x in xs]
        shape = np.broadcast_shapes(theta.shape[:-1], *(x.shape[:-1] for x in xs))
        th = np.broadcast_to(theta, shape + theta.shape[-1:]).reshape(-1, theta.shape[-1])
        flat = [np.broadcast_to(x, shape + x.shape[-1:]).reshape(-1, x.shape[-1]) for x in xs]
        return th, flat, shape

    def inverse_dynamics(self, theta, q, qd, qdd) -> torch.Tensor:
        """``tau [..., n]`` (torch float64); theta ``[..., P]`` broadcast against the states ``[..., n]``."""
        th, (q, qd, qdd), shape = self._flat(theta, q, qd, qdd)
        rigid, coulomb = self.split(th)
        same = bool((th == th[:1]).all())  # one parameter set: sim's shared-theta launch
        tau = rb.inverse_dynamics(self.tree, rigid[0] if same else rigid, q, qd, qdd)
        tau = tau + coulomb * self.coulomb_sign_of(qd)
        return torch.as_tensor(tau.reshape(shape + (self.n_dof,)))

    def potential(self, theta, q) -> torch.Tensor:
        """V (J) ``[...]`` (sim's energy: Newton's zero) at theta ``[..., P]``, q ``[..., n]``."""
        th, (q,), shape = self._flat(theta, q)
        rigid = self.split(th)[0]
        same = bool((th == th[:1]).all())
        V = rb.energy(self.tree, rigid[0] if same else rigid, q, np.zeros_like(q))[1]
        return torch.as_tensor(V.reshape(shape))

    def dynamics(self, theta) -> TreeSysIdDynamics:
        """The numpy DynamicsModel of parameters ``theta [P]``."""
        rigid, coulomb = self.split(np.asarray(theta, dtype=np.float64))
        return TreeSysIdDynamics(rb.RigidBodyModel(self.tree, rigid), coulomb, self)

    # ---- physically consistent parametrisation -------------------------------------------------
    def consistent_init(self, theta0) -> tuple[torch.Tensor, dict]:
        """Unconstrained ``z`` whose :meth:`consistent_theta` is the nearest consistent point to
        ``theta0`` (pseudo-inertias projected onto SPD), and the fixed per-body scales."""
        th0 = np.asarray(theta0, dtype=np.float64)
        n, nb = self.n_dof, self.n_bodies
        z, scales = [], []
        for b in range(nb):
            J = _pseudo(th0[PARAMS_PER_BODY * b : PARAMS_PER_BODY * (b + 1)])
            w, U = np.linalg.eigh(J)
            floor = _PSEUDO_FLOOR * max(w.max(), 1e-12)
            J = (U * np.maximum(w, floor)) @ U.T
            s = np.sqrt(np.diag(J))
            L = np.linalg.cholesky(J / np.outer(s, s))
            z += [np.log(np.diag(L)), L[np.tril_indices(4, -1)]]
            scales.append(s)
        k = nb * PARAMS_PER_BODY
        for _ in self.blocks:  # squares: start at sqrt of a positive floor
            vals = th0[k : k + n]
            z.append(np.sqrt(np.maximum(vals, 1e-6 * max(np.abs(vals).max(), 1e-6))))
            k += n
        ctx = {"scales": torch.as_tensor(np.stack(scales))}
        return torch.as_tensor(np.concatenate(z)), ctx

    def consistent_theta(self, z: torch.Tensor, ctx: dict) -> torch.Tensor:
        """theta ``[P]`` of the unconstrained ``z`` (see :meth:`consistent_init`)."""
        n = self.n_bodies
        zb = z[: PARAMS_PER_BODY * n].reshape(n, PARAMS_PER_BODY)
        rows, cols = np.tril_indices(4, -1)
        L = torch.diag_embed(torch.exp(zb[:, :4]))
        L = L.index_put((torch.arange(n)[:, None], torch.as_tensor(rows), torch.as_tensor(cols)), zb[:, 4:])
        s = ctx["scales"]
        J = s[:, :, None] * (L @ L.transpose(1, 2)) * s[:, None, :]  # [n, 4, 4]
        Sig = J[:, :3, :3]
        I_o = torch.diagonal(Sig, dim1=1, dim2=2).sum(-1)[:, None, None] * torch.eye(3, dtype=z.dtype) - Sig
        iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
        bodies = torch.cat([J[:, 3, 3:4], J[:, :3, 3], I_o[:, iu[0], iu[1]]], -1)  # [n, 10]
        return torch.cat([bodies.reshape(-1), z[PARAMS_PER_BODY * n :] ** 2])


class TreeSysIdDynamics:
    """A fitted tree model as a float64 numpy DynamicsModel: ``base`` (sim's rigid-body model of the
    fitted inertial, armature and viscous parameters) plus the Coulomb term ``coulomb [n] * s(qd)``:
    ``tau = H qdd + c + g + D qd + F_c s(qd)``. H, c, g and the energy are the base model's."""

    def __init__(self, base: rb.RigidBodyModel, coulomb: np.ndarray, description: TreeRegressor):
        self.base = base
        self.coulomb = np.asarray(coulomb, dtype=np.float64).copy()
        self.description = description
        self.n_dof = base.n_dof
        self.name = base.name

    def friction(self, qd) -> np.ndarray:
        """The Coulomb force ``[B, n]`` at ``qd`` (the viscous term is the base model's damping)."""
        return self.coulomb * self.description.coulomb_sign_of(qd)

    def mass_matrix(self, q):
        return self.base.mass_matrix(q)

    def coriolis(self, q, qd):
        return self.base.coriolis(q, qd)

    def gravity(self, q):
        return self.base.gravity(q)

    def inverse(self, q, qd, qdd):
        return self.base.inverse(q, qd, qdd) + self.friction(qd)

    def forward(self, q, qd, tau):
        return self.base.forward(q, qd, np.asarray(tau, dtype=np.float64) - self.friction(qd))

    def energy(self, q, qd):
        return self.base.energy(q, qd)

    def terms_batch(self, q, qd, qd_energy):
        """:func:`sim.protocol.batched_terms`: the base model's ``(H, c + g + D qd, T, V)`` with the
        Coulomb term added to b (one evaluation)."""
        h, b, t, v = self.base.terms_batch(q, qd, qd_energy)
        return h, b + self.friction(np.asarray(qd, dtype=np.float64)), t, v

    def terms_at(self, q: list[float], qd: list[float], qd_energy: list[float]):
        """:func:`sim.protocol.terms_at`: :meth:`terms_batch` at one state (the base model's
        single-state call; the Coulomb term by its batched law at B = 1: the same bits)."""
        h, b, t, v = self.base.terms_at(q, qd, qd_energy)
        return h, [bi + fi for bi, fi in zip(b, self._friction_at(qd), strict=True)], t, v

    def inverse_at(self, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
        """``tau`` (n floats) at one state: the base model's single-state call plus the Coulomb term
        (its batched law at B = 1, so one state and a fleet's batch give the same numbers)."""
        return [t + fi for t, fi in zip(self.base.inverse_at(q, qd, qdd), self._friction_at(qd), strict=True)]

    def _friction_at(self, qd: list[float]) -> list[float]:
        """:meth:`friction` at one state (n floats): the batched law at B = 1, a fleet's bits."""
        return self.friction(np.array([qd], dtype=np.float64))[0].tolist()


def _np(x) -> np.ndarray:
    return (
        x.detach().to(torch.float64).cpu().numpy() if torch.is_tensor(x) else np.asarray(x, dtype=np.float64)
    )


def _pseudo(th: np.ndarray) -> np.ndarray:
    """4x4 pseudo-inertia of one body's 10 parameters."""
    I_o = sym3(th[4:10])
    J = np.zeros((4, 4))
    J[:3, :3] = 0.5 * np.trace(I_o) * np.eye(3) - I_o
    J[:3, 3] = J[3, :3] = th[1:4]
    J[3, 3] = th[0]
    return J


def tree_from_system(
    name_or_path: str | Path,
    *,
    armature: bool = True,
    friction: bool | None = False,
    coulomb: bool = False,
    coulomb_v_eps: float = COULOMB_V_EPS,
    coulomb_sign: str = COULOMB_SIGN,
) -> TreeRegressor:
    """The sysid description of a system ``sim.load_system`` knows (a registered name or a robot file).

    theta0's viscous entries are the system's nominal damping; ``friction=None`` identifies them where
    the system has damping. Raises :class:`sim.errors.UnknownSystemError` for an unknown name.
    """
    import sim

    system = sim.load_system(name_or_path)
    if friction is None:
        friction = bool(system.damping.any())
    return TreeRegressor(
        tree_from_spec(system.spec, damping=True),
        armature=armature,
        friction=friction,
        coulomb=coulomb,
        coulomb_v_eps=coulomb_v_eps,
        coulomb_sign=coulomb_sign,
    )
