"""The float64 rigid-body dynamics of a robot from its kinematic tree: the one implementation of
H(q), c(q, qd), g(q), inverse and forward dynamics, energy and the inertial-parameter regressor that
the emulator's plant, the controllers' nominal models and the system identification use.

The tree is :mod:`sim.kinematic_tree`'s (read from the robot's Newton model, registered robot or
robot file), parameters ``theta [P]`` as documented there:

    tau = H(q) qdd + c(q, qd) + g(q) + D qd = A(q, qd, qdd) theta,

H including the armature, D the viscous damping. The computations are the float64 Warp kernels of
:mod:`warp_kernels.tree_dynamics` (Featherstone's RNEA in body coordinates, H by RNEA columns,
Cholesky solves, RK4), one thread per state: batched over ``[B, n]`` numpy arrays here
(:func:`inverse_dynamics`, :func:`forward_dynamics`, :func:`terms`, :func:`energy`, :func:`regressor`;
theta ``[P]`` shared or ``[B, P]`` one set per state), and for one state through recorded Warp
launches replayed directly (:meth:`RigidBodyModel.single_state`: what the emulator's plant integrates;
one RK4 step ~8-10 us for the 2-DoF robots and the 4-DoF WAM on the 2-core CI machine).

:class:`RigidBodyModel` is the :class:`sim.protocol.DynamicsModel` of a tree and one parameter vector;
:func:`rigid_body_model` builds it for a system ``sim.load_system`` returns. Validated against Newton
(float32 inside: ~1e-6 relative) and the closed forms of :mod:`sim.analytic` in
``tests/test_sim_rigid_body.py``.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from sim.integrate import check_batch
from sim.kinematic_tree import JOINT_CODES, KinematicTree, tree_from_spec

Array = np.ndarray
_LAUNCHERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def launcher(tree: KinematicTree):
    """The (cached per tree) :class:`warp_kernels.tree_launcher.TreeDynamics` of ``tree``."""
    dyn = _LAUNCHERS.get(tree)
    if dyn is None:
        from warp_kernels.tree_launcher import TreeDynamics

        c = tree.pose_constants
        s_w, s_v = tree.motion_subspace
        dyn = TreeDynamics(
            parent=tree.parent,
            dof=tree.dof,
            kind=[JOINT_CODES[k] for k in tree.kinds],
            body=tree.body,
            rot_a=c.A,
            rot_b=c.B,
            rot_c=c.C,
            t_p=tree.t_p,
            t_c=tree.t_c,
            ax_p=c.ax_p,
            s_w=s_w,
            s_v=s_v,
            gravity=tree.gravity,
        )
        _LAUNCHERS[tree] = dyn
    return dyn


_SCRATCH = threading.local()  # per thread: {(id(launcher), B): (launcher, TreeWork)}
_SCRATCH_ENTRIES = 16  # per thread; the oldest is dropped first
_SCRATCH_MAX_STATES = 64  # larger batches get fresh scratch (~2 kB per state and body)


def _work(dyn: Any, b: int) -> Any:
    """Scratch for B = b states on ``dyn``: for small batches (a controller's few states per tick)
    reused by the calling thread, since allocating it costs ~100 us; fresh otherwise."""
    if b > _SCRATCH_MAX_STATES:
        return dyn.new_work(b)
    cache = getattr(_SCRATCH, "works", None)
    if cache is None:
        cache = _SCRATCH.works = {}
    hit = cache.get((id(dyn), b))
    if hit is None or hit[0] is not dyn:
        if len(cache) >= _SCRATCH_ENTRIES:
            del cache[next(iter(cache))]
        hit = cache[(id(dyn), b)] = (dyn, dyn.new_work(b))
    return hit[1]


def _wp(x: Array) -> Any:
    import warp as wp

    return wp.array(np.ascontiguousarray(x, dtype=np.float64), dtype=wp.float64, device="cpu")


def _zeros(*shape: int) -> Any:
    import warp as wp

    return wp.zeros(shape, dtype=wp.float64, device="cpu")


def _states(tree: KinematicTree, theta, *xs) -> tuple[Any, Any, list]:
    """(launcher, theta as [M, P], the states as [B, n] Warp arrays)."""
    dyn = launcher(tree)
    theta = np.asarray(theta, dtype=np.float64)
    b = np.asarray(xs[0]).shape[0]
    if theta.ndim == 2 and theta.shape[0] not in (1, b):
        raise ValueError(f"theta must be [P] or [B={b}, P], got {list(theta.shape)}")
    return dyn, dyn.params(theta), [_wp(x) for x in xs]


def inverse_dynamics(tree: KinematicTree, theta, q, qd, qdd) -> Array:
    """``tau [B, n]`` (N m / N) at ``q, qd, qdd [B, n]``; theta ``[P]`` or ``[B, P]``."""
    dyn, th, (a, b, c) = _states(tree, theta, q, qd, qdd)
    out = _zeros(*a.shape)
    dyn.inverse(th, a, b, c, out, _work(dyn, a.shape[0]))
    return out.numpy()


def forward_dynamics(tree: KinematicTree, theta, q, qd, tau) -> Array:
    """``qdd [B, n]`` = H^-1 (tau - c - g - D qd) (Cholesky solve; NaN where H is not SPD)."""
    dyn, th, (a, b, c) = _states(tree, theta, q, qd, tau)
    out = _zeros(*a.shape)
    dyn.forward(th, a, b, c, out, None, _work(dyn, a.shape[0]))
    return out.numpy()


def terms(tree: KinematicTree, theta, q, qd) -> tuple[Array, Array, Array]:
    """H ``[B, n, n]`` (armature included), c = C(q, qd) qd and g = dV/dq ``[B, n]`` (no damping)."""
    dyn, th, (a, b) = _states(tree, theta, q, qd)
    B, n = a.shape
    H, c, g = _zeros(B, n, n), _zeros(B, n), _zeros(B, n)
    dyn.terms(th, a, b, H, c, g, _work(dyn, B))
    return H.numpy(), c.numpy(), g.numpy()


def energy(tree: KinematicTree, theta, q, qd) -> tuple[Array, Array]:
    """Kinetic T and potential V (J, Newton's zero), each ``[B]``."""
    dyn, th, (a, b) = _states(tree, theta, q, qd)
    T, V = _zeros(a.shape[0]), _zeros(a.shape[0])
    dyn.energy(th, a, b, T, V, _work(dyn, a.shape[0]))
    return T.numpy(), V.numpy()


def regressor(tree: KinematicTree, q, qd, qdd) -> Array:
    """``A(q, qd, qdd) [B, n, P]`` with ``tau = A theta`` (column k: the inverse dynamics at e_k)."""
    dyn, _, (a, b, c) = _states(tree, np.zeros(tree.n_params), q, qd, qdd)
    out = _zeros(a.shape[0], tree.n_dof, tree.n_params)
    dyn.regressor(a, b, c, out, _work(dyn, a.shape[0]))
    return out.numpy()


@dataclass(frozen=True, eq=False)
class RigidBodyModel:
    """The :class:`sim.protocol.DynamicsModel` of a kinematic tree with parameters ``theta [P]``
    (numpy ``[B, n]`` in and out, float64): ``tau = H qdd + c + g + D qd``.

    Up to ``SMALL_BATCH`` states (a controller's few per tick) every method replays recorded Warp
    launches state by state on buffers of the calling thread (so a model may be shared between
    threads; a batched launch costs tens of us of argument packing and allocation); more run one batched
    launch. :meth:`single_state` gives a plant its own evaluator.
    """

    SMALL_BATCH = 8

    tree: KinematicTree
    theta: Array
    _local: threading.local = field(default_factory=threading.local, init=False, repr=False)

    def __post_init__(self) -> None:
        theta = np.array(self.theta, dtype=np.float64)
        if theta.shape != (self.tree.n_params,):
            raise ValueError(f"theta must have shape ({self.tree.n_params},), got {theta.shape}")
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)

    def __reduce__(self):
        """Pickled as (tree, theta): the Warp buffers and recorded launches are rebuilt where it is loaded."""
        return (RigidBodyModel, (self.tree, self.theta))

    @property
    def name(self) -> str:
        return self.tree.name

    @property
    def n_dof(self) -> int:
        return self.tree.n_dof

    @property
    def damping(self) -> Array:
        """Viscous damping ``[n]`` (N m s/rad or N s/m)."""
        return self.tree.split(self.theta)[2].copy()

    @cached_property
    def _theta_wp(self) -> Any:
        return launcher(self.tree).params(self.theta)

    def single_state(self):
        """A new one-state evaluator (:class:`warp_kernels.tree_launcher.SingleStateTree`: ``rk4``,
        ``forward1``, ``minv1``, ``inverse1``, ``terms1``, ``energy1`` on sequences of n floats)."""
        return launcher(self.tree).single_state(self._theta_wp)

    def _one(self):
        one = getattr(self._local, "one", None)
        if one is None:
            one = self._local.one = self.single_state()
        return one

    def _check(self, q, *others: Array) -> tuple[Array, ...]:
        """q and the other state arrays as float64 ``[B, n]`` (a named ShapeError / NonFiniteError)."""
        q = check_batch("q", q, self.n_dof)
        names = ("qd", "qdd/tau")[: len(others)]
        return (q, *(check_batch(nm, x, self.n_dof, like=q) for nm, x in zip(names, others, strict=True)))

    def _small(self, q: Array) -> bool:
        return q.shape[0] <= self.SMALL_BATCH

    def _terms(self, q: Array, qd: Array) -> tuple[Array, Array, Array]:
        if self._small(q):
            one = self._one()
            rows = [one.terms1(a, b) for a, b in zip(q.tolist(), qd.tolist(), strict=True)]
            return tuple(np.stack(x) for x in zip(*rows, strict=True))
        return terms(self.tree, self.theta, q, qd)

    def mass_matrix(self, q: Array) -> Array:
        """H(q) ``[B, n, n]`` (kg m^2, kg m or kg by joint types), armature included."""
        (q,) = self._check(q)
        return self._terms(q, np.zeros_like(q))[0]

    def gravity(self, q: Array) -> Array:
        """g(q) = dV/dq ``[B, n]`` (N m or N)."""
        (q,) = self._check(q)
        return self._terms(q, np.zeros_like(q))[2]

    def coriolis(self, q: Array, qd: Array) -> Array:
        """c(q, qd) = C(q, qd) qd ``[B, n]``."""
        return self._terms(*self._check(q, qd))[1]

    def inverse(self, q: Array, qd: Array, qdd: Array) -> Array:
        """tau = H qdd + c + g + D qd ``[B, n]``."""
        q, qd, qdd = self._check(q, qd, qdd)
        if self._small(q):
            one = self._one()
            return np.array(
                [one.inverse1(*x) for x in zip(q.tolist(), qd.tolist(), qdd.tolist(), strict=True)]
            )
        return inverse_dynamics(self.tree, self.theta, q, qd, qdd)

    def forward(self, q: Array, qd: Array, tau: Array) -> Array:
        """qdd = H^-1 (tau - c - g - D qd) ``[B, n]`` (Cholesky solve)."""
        q, qd, tau = self._check(q, qd, tau)
        if self._small(q):
            one = self._one()
            return np.array(
                [one.forward1(*x) for x in zip(q.tolist(), qd.tolist(), tau.tolist(), strict=True)]
            )
        return forward_dynamics(self.tree, self.theta, q, qd, tau)

    def energy(self, q: Array, qd: Array) -> tuple[Array, Array]:
        """Kinetic T and potential V (J), each ``[B]`` (V with Newton's zero)."""
        return self._energy(*self._check(q, qd))

    def _energy(self, q: Array, qd: Array) -> tuple[Array, Array]:
        if self._small(q):
            one = self._one()
            rows = [one.energy1(a, b) for a, b in zip(q.tolist(), qd.tolist(), strict=True)]
            return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
        return energy(self.tree, self.theta, q, qd)

    @cached_property
    def _damping(self) -> Array:
        return self.damping

    def terms_batch(self, q: Array, qd: Array, qd_energy: Array) -> tuple[Array, Array, Array, Array]:
        """:func:`sim.protocol.batched_terms` in one H / c / g evaluation and one energy evaluation:
        ``(H [B, n, n], b = c + g + D qd [B, n], T(q, qd_energy) [B], V [B])``, the inverse model
        ``tau = H qdd + b``; the same kernels at one state as at many, so a fleet's batch and one
        episode's state give the same numbers."""
        q, qd = self._check(q, qd)
        qe = check_batch("qd_energy", qd_energy, self.n_dof, like=q)
        h, c, g = self._terms(q, qd)
        t, v = self._energy(q, qe)
        return h, c + g + qd * self._damping, t, v

    def terms_at(
        self, q: list[float], qd: list[float], qd_energy: list[float]
    ) -> tuple[list[list[float]], list[float], float, float]:
        """:func:`sim.protocol.terms_at`: :meth:`terms_batch` at one state on floats (the recorded
        single-state launches of the same kernels, b's sum in the same order: the same bits)."""
        one = self._one()
        h, c, g = (x.tolist() for x in one.terms1(q, qd))
        t, v = one.energy1(q, qd_energy)
        b = [ci + gi + vi * di for ci, gi, vi, di in zip(c, g, qd, self._damping_list, strict=True)]
        return h, b, t, v

    @cached_property
    def _damping_list(self) -> list[float]:
        return self._damping.tolist()

    def inverse_at(self, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
        """``tau`` (n floats) at one state (:func:`sim.protocol.inverse_at`): the recorded single-state
        launch of :meth:`inverse`'s kernel, without the batch checks."""
        return self._one().inverse1(q, qd, qdd)


_TREES: dict[int, tuple[object, dict[bool, KinematicTree]]] = {}  # id(spec) -> (spec, trees)


def rigid_body_model(system, damping: bool | None = None) -> RigidBodyModel:
    """The rigid-body model, with its nominal parameters, of a system ``sim.load_system`` returns (or
    of a :class:`sim.robots.RobotSpec`); viscous damping as the system has it (``damping=None``) or on
    / off. The tree is read once per spec object (building the Newton model costs ~0.1 s)."""
    spec = getattr(system, "spec", system)
    if damping is None:
        damping = bool(np.any(getattr(system, "damping", spec.damping)))
    held = _TREES.get(id(spec))
    if held is None or held[0] is not spec:
        held = _TREES[id(spec)] = (spec, {})
    trees = held[1]
    if damping not in trees:
        trees[damping] = tree_from_spec(spec, damping=bool(damping))
    tree = trees[damping]
    return RigidBodyModel(tree, tree.theta0)
