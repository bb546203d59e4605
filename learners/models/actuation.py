"""Friction and actuator models around any physics model (paper Sec. "Actuator Models and Friction").

Sign convention. ``u`` is the motor command (what the data set calls ``tau``), ``tau_rb`` the
generalised force the inner, conservative model needs (``tau_rb = H qdd + c + g``) and
``f(qd) [S, B, n]`` the friction torque the motor has to overcome. ``f`` has the sign of ``qd``
(``f_i qd_i >= 0``), so the friction force acting on the system, ``-f``, opposes motion and only
dissipates power (``-f . qd <= 0``); it is not part of the energy.

- white-box actuator (the paper's ``tau = u + tau_f`` with ``tau_f = -f``)::

      u = tau_rb + f(qd)                 inverse_t = inner.inverse_t + f
      qdd = inner.forward(q, qd, u - f)  forward_t

- black-box actuator (Gupta et al.; ``tau = G(q) u - rho qd``)::

      G(q) u = tau_rb + f(qd)            inverse_t = G^-1 (inner.inverse_t + f)
      qdd = inner.forward(q, qd, G u - f)

  ``G(q) = I + Delta(q)``, ``Delta`` a stacked MLP of the sin/cos features of q with a zero output
  layer (so ``G = I`` at initialisation). :meth:`Actuated.regularizer` is the magnitude penalty
  ``penalty * mean_b ||G(q_b) - I||_F^2`` per seed, for the training loss to add.

Friction (:class:`FrictionConfig`, :class:`StackedFriction`), per joint, parameters ``[S, n]``,
non-negative through ``softplus`` of raw parameters, ``s(qd)`` the smooth sign :func:`smooth_sign`
(shape ``"tanh"``: ``tanh(qd / v_eps)``, or ``"tanh3"``: ``tanh(qd / v_eps)^3``, width ``v_eps``)::

      f(qd) = (F_c + dF exp(-(qd / v_s)^2)) s(qd) + D qd

with viscous ``D`` (N m s/rad), Coulomb ``F_c`` (N m), stiction excess ``dF = F_s - F_c >= 0`` (so the
static friction ``F_s = F_c + dF >= F_c`` by construction) and Stribeck velocity ``v_s`` (rad/s).
``stribeck=True`` switches on Coulomb and stiction together (the Stribeck curve); each term can be
switched separately. (Units are N and m/s for prismatic joints.)

Torque scale (``tau_scale`` s, N m per model force unit; 1 by default): the inner model and the
friction coefficients work in units of s N m, so that a structured model's ``H = L L^T + eps I`` is
O(1) for the small inertias of the Quanser systems (~1e-4 kg m^2, below a typical eps). Every force
the wrapper returns is in N m: ``u = s G^-1 (tau_rb' + f'(qd))``, ``H = s H'``, ``c = s c'``,
``g = s g'``, ``(T, V) = s (T', V')``, and in (q, p) coordinates ``p = s p'``. The scale is not
learned; ``tau_scale=AUTO_TAU_SCALE`` (0) takes it from the training data in :meth:`Actuated.fit_scales`
(``std(tau_0) / std(qdd_0)``, joint 0's effective inertia) and keeps it in the state dict. (The loss is
normalised per joint by the data's variance, so the unit only matters to the parametrisation: it is
a property of the model, which every consumer of the trained model needs, not of the trainer.)

Hamiltonian inner models (``coords == "p"``) are supported in both coordinates: friction is
evaluated at ``qd = velocity(q, p)`` in ``rhs_native_t`` / ``inverse_native_t`` / ``rhs_t`` (so the
Hamiltonian and multi-step losses and rollouts see it), and at the given ``qd`` in the (q, qd)
``inverse_t`` / ``forward_t``. The feed-forward baseline (no physics, its nets absorb any friction)
and ``sysid`` (least-squares fit with its own friction columns) raise :class:`ConfigError`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from learners.errors import ConfigError
from learners.models.base import StackedModel
from learners.models.views import ActuatedDynamics
from learners.nets import FeatureTransform, StackedMLP, small_solve

ACTUATORS = ("whitebox", "blackbox")
FRICTION_TERMS = ("viscous", "coulomb", "stiction", "stribeck")
SMOOTH_SIGNS = ("tanh", "tanh3")  # shapes of the smooth sign(qd) of the Coulomb / stiction terms
AUTO_TAU_SCALE = 0.0  # tau_scale value meaning "from the training data" (Actuated.fit_scales)
ACTUATOR_SEED_OFFSET = 1_000_003  # G(q) net of seed s is drawn from Generator(s + offset)
STRIBECK_VELOCITY_MIN = 1e-4  # rad/s: floor of the learned Stribeck velocity
UNSUPPORTED_INNER = ("ffnn", "sysid")


def smooth_sign(qd, v_eps: float, shape: str = "tanh"):
    """A smooth, odd ``sign(qd)`` for Coulomb-type friction: numpy array, torch tensor or Python float
    in, same out.

    ``shape="tanh"``: ``tanh(qd / v_eps)`` (slope ``1 / v_eps`` at rest); ``"tanh3"``:
    ``tanh(qd / v_eps)^3``, zero slope at rest, so a linearisation at rest (an LQR design) does not read
    the Coulomb force as a huge viscous damping ``F_c / v_eps``. ``v_eps`` (rad/s or m/s, > 0) sets the
    width; both are finite with finite derivatives everywhere (never ``tanh(qd / 0)``)."""
    if shape not in SMOOTH_SIGNS:
        raise ConfigError(f"unknown smooth sign {shape!r}; known: {', '.join(SMOOTH_SIGNS)}")
    if not v_eps > 0:
        raise ConfigError(f"the smooth sign's width v_eps must be > 0, got {v_eps}")
    if isinstance(qd, float):  # one joint of one state (a controller's tick): no numpy overhead
        t = math.tanh(qd / v_eps)
    elif isinstance(qd, torch.Tensor):  # (an isinstance of torch.Tensor costs ~0.4 us: second)
        t = torch.tanh(qd / v_eps)
    else:
        t = np.tanh(np.asarray(qd) / v_eps)
    return t if shape == "tanh" else t * t * t


def inv_softplus(x: float) -> float:
    """``y`` with ``softplus(y) = x`` (x > 0), stable for small and large x."""
    if not x > 0:
        raise ConfigError(f"a softplus-parametrised coefficient needs an initial value > 0, got {x}")
    return x + math.log(-math.expm1(-x))


@dataclass
class FrictionConfig:
    """Which friction terms to learn and their initial values (SI units of the joints)."""

    viscous: bool = True
    coulomb: bool = True
    stiction: bool = False
    stribeck: bool = False  # Coulomb + stiction (Stribeck curve); viscous per its own flag
    v_eps: float = 0.01  # rad/s: width of the smooth sign(qd) (smooth_sign)
    sign: str = "tanh"  # shape of the smooth sign: "tanh" or "tanh3" (zero slope at rest)
    stribeck_velocity: float = 0.1  # rad/s: initial v_s of exp(-(qd / v_s)^2)
    learn_stribeck_velocity: bool = True
    init_viscous: float = 0.01  # N m s/rad
    init_coulomb: float = 0.01  # N m
    init_stiction: float = 0.01  # N m (the excess F_s - F_c)

    def __post_init__(self) -> None:
        for k in ("v_eps", "stribeck_velocity", "init_viscous", "init_coulomb", "init_stiction"):
            v = float(getattr(self, k))
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"friction {k} must be a positive number, got {getattr(self, k)!r}")
            setattr(self, k, v)
        if self.sign not in SMOOTH_SIGNS:
            raise ConfigError(f"friction sign must be one of {', '.join(SMOOTH_SIGNS)}, got {self.sign!r}")

    @property
    def use_viscous(self) -> bool:
        return bool(self.viscous)

    @property
    def use_coulomb(self) -> bool:
        return bool(self.coulomb or self.stribeck)

    @property
    def use_stiction(self) -> bool:
        return bool(self.stiction or self.stribeck)

    @property
    def enabled(self) -> bool:
        return self.use_viscous or self.use_coulomb or self.use_stiction

    @classmethod
    def from_terms(cls, terms: str | Sequence[str], **kw) -> FrictionConfig:
        """From a list of term names (or a comma-separated string), e.g. ``"viscous,coulomb"``;
        all other terms off; ``kw`` sets the numeric fields."""
        if isinstance(terms, str):
            terms = [t.strip() for t in terms.split(",") if t.strip()]
        unknown = sorted(set(terms) - set(FRICTION_TERMS))
        if unknown:
            raise ConfigError(f"unknown friction term(s) {unknown}; known: {', '.join(FRICTION_TERMS)}")
        return cls.from_dict({**{t: t in terms for t in FRICTION_TERMS}, **kw})

    @classmethod
    def from_dict(cls, d: dict) -> FrictionConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown friction option(s) {unknown}; known: {', '.join(sorted(known))}")
        return cls(**d)


class StackedFriction(torch.nn.Module):
    """Learnable, non-negative per-joint friction for S seeds; parameters ``raw_* [S, n]``.

    Only the active terms have parameters (they are what ``state_dict`` holds). ``forward(qd)``
    takes ``qd [S, ..., n]`` and returns ``f(qd)`` of the same shape (module docstring).
    """

    def __init__(self, cfg: FrictionConfig, n_dof: int, n_seeds: int, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.cfg = cfg
        self.n_dof, self.S = int(n_dof), int(n_seeds)

        def raw(value: float) -> torch.nn.Parameter:
            return torch.nn.Parameter(torch.full((self.S, self.n_dof), inv_softplus(value), dtype=dtype))

        if cfg.use_viscous:
            self.raw_viscous = raw(cfg.init_viscous)
        if cfg.use_coulomb:
            self.raw_coulomb = raw(cfg.init_coulomb)
        if cfg.use_stiction:
            self.raw_stiction = raw(cfg.init_stiction)
            v0 = inv_softplus(max(cfg.stribeck_velocity - STRIBECK_VELOCITY_MIN, 1e-12))
            vs = torch.full((self.S, self.n_dof), v0, dtype=dtype)
            if cfg.learn_stribeck_velocity:
                self.raw_stribeck_velocity = torch.nn.Parameter(vs)
            else:
                self.register_buffer("raw_stribeck_velocity", vs)

    def coefficients(self) -> dict[str, torch.Tensor]:
        """The active coefficients ``[S, n]``: ``viscous`` D, ``coulomb`` F_c, ``stiction`` dF,
        ``static`` F_s = F_c + dF, ``stribeck_velocity`` v_s."""
        sp = torch.nn.functional.softplus
        out: dict[str, torch.Tensor] = {}
        if self.cfg.use_viscous:
            out["viscous"] = sp(self.raw_viscous)
        if self.cfg.use_coulomb:
            out["coulomb"] = sp(self.raw_coulomb)
        if self.cfg.use_stiction:
            out["stiction"] = sp(self.raw_stiction)
            out["static"] = out["stiction"] + out.get("coulomb", 0.0)
            out["stribeck_velocity"] = sp(self.raw_stribeck_velocity) + STRIBECK_VELOCITY_MIN
        return out

    def forward(self, qd: torch.Tensor) -> torch.Tensor:
        if qd.shape[0] != self.S or qd.shape[-1] != self.n_dof:
            raise ValueError(f"friction expects qd [S={self.S}, ..., n={self.n_dof}], got {tuple(qd.shape)}")
        shape = (self.S,) + (1,) * (qd.dim() - 2) + (self.n_dof,)
        co = {k: v.reshape(shape) for k, v in self.coefficients().items()}
        return friction_force(qd, co, self.cfg.v_eps, self.cfg.sign)


def friction_force(qd, coefficients: dict, v_eps: float, sign: str = "tanh"):
    """The friction law ``f(qd) = (F_c + dF exp(-(qd / v_s)^2)) s(qd) + D qd`` (module docstring) for a
    numpy array, a torch tensor or a Python float ``qd`` (one joint: float coefficients);
    ``coefficients`` (``viscous``, ``coulomb``, ``stiction``, ``stribeck_velocity``, of
    :meth:`StackedFriction.coefficients`; absent terms are off) broadcast against qd; ``s`` is
    :func:`smooth_sign` of width ``v_eps`` and shape ``sign``. A float is :func:`friction_force_at`'s
    (the one float implementation: a controller's tick evaluates it for all joints at once)."""
    if isinstance(qd, float):
        return friction_force_at([qd], [joint_friction_terms(coefficients)], v_eps, sign, 1.0)[0]
    tensor = isinstance(qd, torch.Tensor)
    f = None
    amp = coefficients.get("coulomb")
    if "stiction" in coefficients:
        exp = torch.exp if tensor else np.exp
        st = coefficients["stiction"] * exp(-((qd / coefficients["stribeck_velocity"]) ** 2))
        amp = st if amp is None else amp + st
    if amp is not None:
        f = amp * smooth_sign(qd, v_eps, sign)
    if "viscous" in coefficients:
        f = coefficients["viscous"] * qd if f is None else f + coefficients["viscous"] * qd
    if f is None:
        return torch.zeros_like(qd) if tensor else np.zeros_like(qd)
    return f


def joint_friction_terms(coefficients: dict) -> tuple[float | None, float | None, float, float | None]:
    """One joint's float coefficients (a dict of :func:`friction_force`) as the tuple
    :func:`friction_force_at` takes: ``(coulomb, stiction, stribeck_velocity, viscous)``, None for an
    absent term (``stribeck_velocity`` 1.0 without stiction: unused)."""
    get = coefficients.get
    st = get("stiction")
    return (
        get("coulomb"),
        st,
        float(coefficients["stribeck_velocity"]) if st is not None else 1.0,
        get("viscous"),
    )


def friction_force_at(
    qd: Sequence[float], joints: Sequence[tuple], v_eps: float, sign: str, scale: float
) -> list[float]:
    """``scale * f(qd_j)`` for the joints of one state, Python floats in and out: the law of
    :func:`friction_force` (its operations, math's exp and tanh), with :func:`smooth_sign`'s checks done
    once per call, not once per joint (a controller's tick). ``joints``: one
    :func:`joint_friction_terms` tuple per joint."""
    smooth_sign(0.0, v_eps, sign)  # the checks (a bad width or shape raises here)
    cube = sign == "tanh3"
    out = []
    for v, (fc, ds, vs, d) in zip(qd, joints, strict=True):
        amp = fc
        if ds is not None:
            st = ds * math.exp(-((v / vs) ** 2))
            amp = st if amp is None else amp + st
        f = None
        if amp is not None:
            t = math.tanh(v / v_eps)
            f = amp * (t * t * t if cube else t)
        if d is not None:
            f = d * v if f is None else f + d * v
        out.append(scale * (0.0 if f is None else f))
    return out


class Actuated(StackedModel):
    """``inner`` (any physics :class:`StackedModel`) with friction, a white- or black-box actuator and
    a torque scale.

    Torch API as every StackedModel, with ``tau`` arguments / results being the motor command ``u``
    (module docstring). Energy, mass matrix, Coriolis and gravity are the inner model's, in N m
    (times the torque scale).
    """

    def __init__(
        self,
        inner: StackedModel,
        friction: FrictionConfig | None = None,
        actuator: str = "whitebox",
        actuator_width: int = 32,
        actuator_depth: int = 2,
        actuator_activation: str = "tanh",
        actuator_penalty: float = 1e-2,
        continuous: Sequence[bool] | None = None,
        tau_scale: float = 1.0,
    ):
        if not isinstance(inner, StackedModel):
            raise ConfigError(f"Actuated wraps a StackedModel, not {type(inner).__name__}")
        if isinstance(inner, Actuated):
            raise ConfigError(f"{inner.name} already has an actuator/friction model")
        if inner.name in UNSUPPORTED_INNER or not inner.has_energy:
            raise ConfigError(
                f"friction / actuator models need a physics model; {inner.name!r} is not one "
                f"(supported: the DeLaN and HNN models, not {', '.join(UNSUPPORTED_INNER)})"
            )
        if actuator not in ACTUATORS:
            raise ConfigError(f"unknown actuator {actuator!r}; known: {', '.join(ACTUATORS)}")
        if not actuator_penalty >= 0:
            raise ConfigError(f"actuator_penalty must be >= 0, got {actuator_penalty}")
        if not (math.isfinite(tau_scale) and tau_scale >= 0):
            raise ConfigError(f"tau_scale must be > 0 (or {AUTO_TAU_SCALE}: from the data), got {tau_scale}")
        super().__init__(inner.n_dof, inner.seeds, inner.dtype)
        self.inner = inner
        self.name = inner.name
        self.coords = inner.coords
        self.has_energy = inner.has_energy
        self.actuator = actuator
        self.actuator_penalty = float(actuator_penalty)
        self.auto_tau_scale = tau_scale == AUTO_TAU_SCALE
        if tau_scale != 1.0:  # a buffer (in the state dict: a fitted scale travels with the weights)
            initial = 1.0 if self.auto_tau_scale else tau_scale
            self.register_buffer("tau_scale", torch.tensor(initial, dtype=self.dtype))
        else:
            self.tau_scale = None
        fr = friction if friction is not None and friction.enabled else None
        self.friction = None if fr is None else StackedFriction(fr, self.n_dof, self.S, self.dtype)
        self.g_net = None
        self._last_q: torch.Tensor | None = None
        if actuator == "blackbox":
            if continuous is None:
                continuous = getattr(inner, "config", {}).get("continuous") or [False] * self.n_dof
            self.features = FeatureTransform(continuous)
            gens = [torch.Generator().manual_seed(s + ACTUATOR_SEED_OFFSET) for s in self.seeds]
            n = self.n_dof
            self.g_net = StackedMLP(
                self.features.dim,
                n * n,
                actuator_width,
                actuator_depth,
                actuator_activation,
                gens,
                self.dtype,
                out_gain=0.0,  # zero output layer: G = I at initialisation
            )
        self.config = dict(
            getattr(inner, "config", {}),
            friction=None if fr is None else asdict(fr),
            actuator=actuator,
            actuator_width=actuator_width,
            actuator_depth=actuator_depth,
            actuator_activation=actuator_activation,
            actuator_penalty=self.actuator_penalty,
            tau_scale=float(tau_scale),
        )

    # ---- units -------------------------------------------------------------------------------
    def scale(self) -> torch.Tensor | float:
        """The torque scale s (N m per model force unit; a 0-dim buffer, or 1.0 without one)."""
        return 1.0 if self.tau_scale is None else self.tau_scale

    def _native_in(self, v: torch.Tensor) -> torch.Tensor:
        """Native velocity for the inner model: p / s (Hamiltonian), qd unchanged (Lagrangian)."""
        return v / self.scale() if self.coords == "p" else v

    def _native_out(self, dv: torch.Tensor) -> torch.Tensor:
        """Native velocity (or its rate) of the inner model in SI: s p', s pdot' or qd, qdd."""
        return dv * self.scale() if self.coords == "p" else dv

    # ---- actuator and friction ---------------------------------------------------------------
    def friction_t(self, qd: torch.Tensor) -> torch.Tensor:
        """Friction torque the motor overcomes, ``f(qd) = s f'(qd) [S, ..., n]`` in N m (sign of qd;
        zero without)."""
        qd = self._t(qd)
        return torch.zeros_like(qd) if self.friction is None else self.scale() * self.friction(qd)

    def actuator_matrix_t(self, q: torch.Tensor) -> torch.Tensor:
        """``G(q) [S, ..., n, n]`` (the identity for the white-box actuator)."""
        q = self._t(q)
        n = self.n_dof
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        if self.g_net is None:
            return eye.expand(*q.shape, n)
        self._last_q = q.detach()
        flat = q.reshape(self.S, -1, n)
        z, _ = self.features.transform(flat)
        delta = self.g_net(z).reshape(*q.shape, n)
        return eye + delta

    def generalized_force_t(self, q, qd, u) -> torch.Tensor:
        """``tau_rb' = G(q) u / s - f'(qd)``: the force the inner model sees (its units) for the motor
        command ``u`` (N m)."""
        q, qd, u = self._t(q), self._t(qd), self._t(u)
        if self.g_net is not None:
            u = (self.actuator_matrix_t(q) @ u.unsqueeze(-1)).squeeze(-1)
        return (u - self.friction_t(qd)) / self.scale()

    def command_t(self, q, qd, tau_rb) -> torch.Tensor:
        """``u = s G(q)^-1 (tau_rb' + f'(qd))``: the motor command (N m) producing the inner model's
        force ``tau_rb'`` (its units)."""
        q, qd, tau_rb = self._t(q), self._t(qd), self._t(tau_rb)
        rhs = tau_rb * self.scale() + self.friction_t(qd)
        return rhs if self.g_net is None else small_solve(self.actuator_matrix_t(q), rhs)

    def regularizer(self, q: torch.Tensor | None = None) -> torch.Tensor:
        """Per-seed actuator magnitude penalty ``[S]``: ``actuator_penalty * mean ||G(q) - I||_F^2``
        over the samples ``q [S, ..., n]`` (or ``[B, n]``); without ``q`` over the states of the
        latest ``G`` evaluation. Zero for the white-box actuator (and before any evaluation)."""
        if self.g_net is None or (q is None and self._last_q is None):
            return torch.zeros(self.S, dtype=self.dtype)
        q = self._t(q) if q is not None else self._last_q
        n = self.n_dof
        z, _ = self.features.transform(q.reshape(self.S, -1, n))
        delta = self.g_net(z)  # [S, B, n*n] = G - I
        return self.actuator_penalty * (delta * delta).sum(-1).mean(-1)

    # ---- dynamics ----------------------------------------------------------------------------
    def inverse_t(self, q, qd, qdd):
        q, qd = self._t(q), self._t(qd)
        return self.command_t(q, qd, self.inner.inverse_t(q, qd, qdd))

    def forward_t(self, q, qd, tau):
        q, qd = self._t(q), self._t(qd)
        return self.inner.forward_t(q, qd, self.generalized_force_t(q, qd, tau))

    def inverse_forward_t(self, q, qd, qdd, tau):
        """``(u_hat = f^-1(q, qd, qdd), qdd_hat = f(q, qd, tau), valid)``, sharing the inner model's
        evaluation where it offers one."""
        q, qd = self._t(q), self._t(qd)
        tau_rb = self.generalized_force_t(q, qd, tau)
        if hasattr(self.inner, "inverse_forward_t"):
            t_hat, qdd_hat, valid = self.inner.inverse_forward_t(q, qd, qdd, tau_rb)
        else:
            t_hat = self.inner.inverse_t(q, qd, qdd)
            qdd_hat, valid = self.inner.forward_t(q, qd, tau_rb)
        return self.command_t(q, qd, t_hat), qdd_hat, valid

    # native coordinates (p = s p' for a Hamiltonian inner model): friction at qd = velocity(q, v)
    def to_native(self, q, qd):
        return self._native_out(self.inner.to_native(self._t(q), self._t(qd)))

    def velocity(self, q, v):
        return self.inner.velocity(q, self._native_in(v))

    def rhs_t(self, q, v, tau):
        vi = self._native_in(v)
        qd = self.inner.velocity(q, vi)
        dx, dv, valid = self.inner.rhs_t(q, vi, self.generalized_force_t(q, qd, tau))
        return dx, self._native_out(dv), valid

    def _need_native(self, what: str):
        if self.coords != "p" or not hasattr(self.inner, what):
            raise ConfigError(f"{self.name} has no (q, p) equations ({what}); it is not a Hamiltonian model")

    def rhs_native_t(self, q, p, tau):
        """``(qd, pdot)`` of Hamilton's equations under the motor command ``tau``."""
        self._need_native("rhs_native_t")
        q, p = self._t(q), self._t(p) / self.scale()
        qd = self.inner.velocity(q, p)
        qd_hat, pdot = self.inner.rhs_native_t(q, p, self.generalized_force_t(q, qd, tau))
        return qd_hat, pdot * self.scale()

    def inverse_native_t(self, q, p, pdot):
        self._need_native("inverse_native_t")
        s = self.scale()
        q, p = self._t(q), self._t(p) / s
        tau_rb = self.inner.inverse_native_t(q, p, self._t(pdot) / s)
        return self.command_t(q, self.inner.velocity(q, p), tau_rb)

    def hamiltonian_t(self, q, p):
        """The inner model's Hamiltonian ``H(q, p) [S, B]`` in J (Hamiltonian inner models)."""
        self._need_native("rhs_native_t")
        q, p = self._t(q), self._t(p) / self.scale()
        if hasattr(self.inner, "hamiltonian_t"):
            return self.scale() * self.inner.hamiltonian_t(q, p)
        if hasattr(self.inner, "ref"):
            T, V = self.inner.ref.energy(q, p)
        else:
            T, V = self.inner.energy_t(q, self.inner.velocity(q, p))
        return self.scale() * (T + V)

    # ---- conservative parts: the inner model's, in N m -----------------------------------------
    def mass_matrix_t(self, q):
        return self.scale() * self.inner.mass_matrix_t(self._t(q))

    def gravity_t(self, q):
        return self.scale() * self.inner.gravity_t(self._t(q))

    def coriolis_t(self, q, qd):
        return self.scale() * self.inner.coriolis_t(self._t(q), self._t(qd))

    def inertial_t(self, q, qdd):
        return self.scale() * self.inner.inertial_t(self._t(q), self._t(qdd))

    def energy_t(self, q, qd):
        T, V = self.inner.energy_t(self._t(q), self._t(qd))
        return self.scale() * T, self.scale() * V

    def fit_scales(self, arrays) -> None:
        """The inner model's scales from the data in its units; first, with ``tau_scale`` 0 (auto),
        the torque scale ``s = std(tau_0) / std(qdd_0)`` (joint 0's effective inertia, N m s^2)."""
        if self.auto_tau_scale and "tau" in arrays and "qdd" in arrays:
            sd_tau, sd_qdd = float(np.std(arrays["tau"][:, 0])), float(np.std(arrays["qdd"][:, 0]))
            s = sd_tau / sd_qdd if sd_tau > 0 and sd_qdd > 0 else 1.0
            self.tau_scale.fill_(s)
        s = float(self.scale())
        scaled = {k: (np.asarray(v) / s if k in ("tau", "p", "pdot") else v) for k, v in arrays.items()}
        self.inner.fit_scales(scaled)

    def dynamics(self, seed_index: int | None = None):
        """The numpy DynamicsModel of the inner model's own fastest path (``inner.dynamics``) with the
        torque scale, friction and actuator added around it in float64 (:class:`ActuatedDynamics`)."""
        return ActuatedDynamics(self, seed_index)


WRAP_OPTIONS = (
    "actuator_width",
    "actuator_depth",
    "actuator_activation",
    "actuator_penalty",
    "continuous",
    "tau_scale",
)


def wrap_model(
    model: StackedModel,
    friction: FrictionConfig | dict | None = None,
    actuator: str = "whitebox",
    **kw,
) -> StackedModel:
    """``model`` with friction, an actuator model and/or a torque scale; ``model`` itself when none
    is asked for (``friction`` None or with no term on, ``actuator="whitebox"``, ``tau_scale`` 1).

    ``friction``: a :class:`FrictionConfig` (or a dict of its fields); ``actuator``: ``"whitebox"``
    (``u = s (tau_rb' + f')``) or ``"blackbox"`` (``G(q) u = s (tau_rb' + f')``); ``kw``:
    ``actuator_width``, ``actuator_depth``, ``actuator_activation``, ``actuator_penalty`` (weight of
    :meth:`Actuated.regularizer`), ``continuous`` (sin/cos features of G's input; default the inner
    model's), ``tau_scale`` (N m per model force unit; ``AUTO_TAU_SCALE``: from the training data).
    Raises :class:`ConfigError` for unknown options and unsupported models.
    """
    if actuator not in ACTUATORS:
        raise ConfigError(f"unknown actuator {actuator!r}; known: {', '.join(ACTUATORS)}")
    unknown = sorted(set(kw) - set(WRAP_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown actuator option(s) {unknown}; known: {', '.join(WRAP_OPTIONS)}")
    if isinstance(friction, dict):
        friction = FrictionConfig.from_dict(friction)
    plain = (friction is None or not friction.enabled) and actuator == "whitebox"
    if plain and float(kw.get("tau_scale", 1.0)) == 1.0:
        return model
    return Actuated(model, friction, actuator, **kw)
