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
non-negative through ``softplus`` of raw parameters, ``s(qd) = tanh(qd / v_eps)`` a smooth sign::

      f(qd) = (F_c + dF exp(-(qd / v_s)^2)) s(qd) + D qd

with viscous ``D`` (N m s/rad), Coulomb ``F_c`` (N m), stiction excess ``dF = F_s - F_c >= 0`` (so the
static friction ``F_s = F_c + dF >= F_c`` by construction) and Stribeck velocity ``v_s`` (rad/s).
``stribeck=True`` switches on Coulomb and stiction together (the Stribeck curve); each term can be
switched separately. (Units are N and m/s for prismatic joints.)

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

import torch

from learners.errors import ConfigError
from learners.models.base import StackedModel
from learners.nets import FeatureTransform, StackedMLP, small_solve

ACTUATORS = ("whitebox", "blackbox")
FRICTION_TERMS = ("viscous", "coulomb", "stiction", "stribeck")
ACTUATOR_SEED_OFFSET = 1_000_003  # G(q) net of seed s is drawn from Generator(s + offset)
STRIBECK_VELOCITY_MIN = 1e-4  # rad/s: floor of the learned Stribeck velocity
UNSUPPORTED_INNER = ("ffnn", "sysid")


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
    v_eps: float = 0.01  # rad/s: smoothing velocity of sign(qd) ~ tanh(qd / v_eps)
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
        f = torch.zeros_like(qd)
        amp = None
        if "coulomb" in co:
            amp = co["coulomb"].expand_as(qd)
        if "stiction" in co:
            st = co["stiction"] * torch.exp(-((qd / co["stribeck_velocity"]) ** 2))
            amp = st if amp is None else amp + st
        if amp is not None:
            f = f + amp * torch.tanh(qd / self.cfg.v_eps)
        if "viscous" in co:
            f = f + co["viscous"] * qd
        return f


class Actuated(StackedModel):
    """``inner`` (any physics :class:`StackedModel`) with friction and a white- or black-box actuator.

    Torch API as every StackedModel, with ``tau`` arguments / results being the motor command ``u``
    (module docstring). Energy, mass matrix, Coriolis and gravity are the inner model's.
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
        super().__init__(inner.n_dof, inner.seeds, inner.dtype)
        self.inner = inner
        self.name = inner.name
        self.coords = inner.coords
        self.has_energy = inner.has_energy
        self.actuator = actuator
        self.actuator_penalty = float(actuator_penalty)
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
        )

    # ---- actuator and friction ---------------------------------------------------------------
    def friction_t(self, qd: torch.Tensor) -> torch.Tensor:
        """Friction torque the motor overcomes, ``f(qd) [S, ..., n]`` (sign of qd; zero without)."""
        qd = self._t(qd)
        return torch.zeros_like(qd) if self.friction is None else self.friction(qd)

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
        """``tau_rb = G(q) u - f(qd)``: the force the inner model sees for motor command ``u``."""
        q, qd, u = self._t(q), self._t(qd), self._t(u)
        if self.g_net is not None:
            u = (self.actuator_matrix_t(q) @ u.unsqueeze(-1)).squeeze(-1)
        return u - self.friction_t(qd)

    def command_t(self, q, qd, tau_rb) -> torch.Tensor:
        """``u = G(q)^-1 (tau_rb + f(qd))``: the motor command producing the force ``tau_rb``."""
        q, qd, tau_rb = self._t(q), self._t(qd), self._t(tau_rb)
        rhs = tau_rb + self.friction_t(qd)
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

    # native coordinates: friction at qd = velocity(q, v)
    def to_native(self, q, qd):
        return self.inner.to_native(self._t(q), self._t(qd))

    def velocity(self, q, v):
        return self.inner.velocity(q, v)

    def rhs_t(self, q, v, tau):
        qd = self.inner.velocity(q, v)
        return self.inner.rhs_t(q, v, self.generalized_force_t(q, qd, tau))

    def _need_native(self, what: str):
        if self.coords != "p" or not hasattr(self.inner, what):
            raise ConfigError(f"{self.name} has no (q, p) equations ({what}); it is not a Hamiltonian model")

    def rhs_native_t(self, q, p, tau):
        """``(qd, pdot)`` of Hamilton's equations under the motor command ``tau``."""
        self._need_native("rhs_native_t")
        q, p = self._t(q), self._t(p)
        qd = self.inner.velocity(q, p)
        return self.inner.rhs_native_t(q, p, self.generalized_force_t(q, qd, tau))

    def inverse_native_t(self, q, p, pdot):
        self._need_native("inverse_native_t")
        q, p = self._t(q), self._t(p)
        return self.command_t(q, self.inner.velocity(q, p), self.inner.inverse_native_t(q, p, pdot))

    def hamiltonian_t(self, q, p):
        """The inner model's Hamiltonian ``H(q, p) [S, B]`` (Hamiltonian inner models)."""
        self._need_native("rhs_native_t")
        q, p = self._t(q), self._t(p)
        if hasattr(self.inner, "hamiltonian_t"):
            return self.inner.hamiltonian_t(q, p)
        if hasattr(self.inner, "ref"):
            T, V = self.inner.ref.energy(q, p)
        else:
            T, V = self.inner.energy_t(q, self.inner.velocity(q, p))
        return T + V

    # ---- conservative parts: the inner model's ----------------------------------------------
    def mass_matrix_t(self, q):
        return self.inner.mass_matrix_t(self._t(q))

    def gravity_t(self, q):
        return self.inner.gravity_t(self._t(q))

    def coriolis_t(self, q, qd):
        return self.inner.coriolis_t(self._t(q), self._t(qd))

    def inertial_t(self, q, qdd):
        return self.inner.inertial_t(self._t(q), self._t(qdd))

    def energy_t(self, q, qd):
        return self.inner.energy_t(self._t(q), self._t(qd))

    def fit_scales(self, arrays) -> None:
        self.inner.fit_scales(arrays)


WRAP_OPTIONS = (
    "actuator_width",
    "actuator_depth",
    "actuator_activation",
    "actuator_penalty",
    "continuous",
)


def wrap_model(
    model: StackedModel,
    friction: FrictionConfig | dict | None = None,
    actuator: str = "whitebox",
    **kw,
) -> StackedModel:
    """``model`` with friction and/or an actuator model; ``model`` itself when neither is asked for
    (``friction`` None or with no term on, and ``actuator="whitebox"``).

    ``friction``: a :class:`FrictionConfig` (or a dict of its fields); ``actuator``: ``"whitebox"``
    (``u = tau_rb + f``) or ``"blackbox"`` (``G(q) u = tau_rb + f``); ``kw``: ``actuator_width``,
    ``actuator_depth``, ``actuator_activation``, ``actuator_penalty`` (weight of
    :meth:`Actuated.regularizer`), ``continuous`` (sin/cos features of G's input; default the inner
    model's). Raises :class:`ConfigError` for unknown options and unsupported models.
    """
    if actuator not in ACTUATORS:
        raise ConfigError(f"unknown actuator {actuator!r}; known: {', '.join(ACTUATORS)}")
    unknown = sorted(set(kw) - set(WRAP_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown actuator option(s) {unknown}; known: {', '.join(WRAP_OPTIONS)}")
    if isinstance(friction, dict):
        friction = FrictionConfig.from_dict(friction)
    if (friction is None or not friction.enabled) and actuator == "whitebox":
        return model
    return Actuated(model, friction, actuator, **kw)
