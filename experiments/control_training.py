"""Training of the control experiments' learned models -- configuration of :mod:`learners` only: DeLaN
(with friction and a torque scale), the FF-NN and the system identification.

:func:`train_delan` and :func:`train_ffnn` train the learned models through :mod:`learners.training`
(the DeLaN with learned viscous + Coulomb friction and a torque scale, the friction and actuator
models of :mod:`learners.models.actuation`); the controllers use their ``dynamics(k)`` views. The
rigid-body models (nominal plant, system identification) are :mod:`sim.rigid_body` and
:mod:`learners.sysid_tree`.
"""

from __future__ import annotations

import math

import numpy as np

V_EPS = 0.02  # rad/s or m/s: velocity scale of the smooth Coulomb term tanh(qd / V_EPS)^3


# ---------------------------------------------------------------------------------------------- training


def fit_sysid(system: str, train: dict, *, ridge: float = 1e-6, joint_weights=None):
    """System identification of ``system`` on ``train`` (``q, qd, qdd, tau``): the tree regressor of
    :mod:`learners.sysid_tree` (every body's inertial parameters, armature, viscous and Coulomb
    friction with the ``tanh(qd / V_EPS)^3`` sign), ridge ``ridge`` toward the nominal parameters,
    rows weighted per joint by ``joint_weights`` (``None`` or ``"std"``, see
    :class:`learners.sysid.SystemIdentification`). Returns the fitted SystemIdentification (one seed;
    ``.dynamics(0)`` is its fast numpy view)."""
    from learners.sysid import SystemIdentification
    from learners.sysid_tree import tree_from_system

    desc = tree_from_system(system, friction=True, coulomb=True, coulomb_v_eps=V_EPS, coulomb_sign="tanh3")
    model = SystemIdentification(desc, desc.theta0, ridge=ridge, joint_weights=joint_weights)
    model.fit({k: np.ascontiguousarray(train[k]) for k in ("q", "qd", "qdd", "tau")})
    return model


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
):
    """Train the structured DeLaN (S seeds stacked) with the combined inverse + forward loss, with
    learned viscous and Coulomb friction (``tanh(qd / V_EPS)^3`` sign, initial coefficients
    ``softplus(-6)``) and the torque scale ``std(tau_0) / std(qdd_0)`` (the actuated joint's effective
    inertia, so the network's mass matrix is O(1) whatever the robot's size) taken from the data; a
    passive joint's loss weight is floored at 1e-2 of the largest torque variance. Returns the model
    (:class:`learners.models.actuation.Actuated`, SI units) and the history."""
    from learners.models.actuation import AUTO_TAU_SCALE

    return _train(
        system,
        train,
        model="delan-structured",
        seeds=list(seeds),
        epochs=epochs,
        width=width,
        depth=depth,
        lr=lr,
        batch_size=batch_size,
        eps=eps,
        activation=activation,
        continuous=None if continuous is None else list(continuous),
        loss=loss,
        friction=["viscous", "coulomb"] if friction else [],
        friction_v_eps=V_EPS,
        friction_sign="tanh3",
        friction_init=math.log1p(math.exp(-6.0)),
        tau_scale=AUTO_TAU_SCALE,
    )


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
    """Train the FF-NN baseline (S seeds stacked; a passive joint's loss weight floored as for
    :func:`train_delan`); returns the StackedModel and the history."""
    return _train(
        system,
        train,
        model="ffnn",
        seeds=list(seeds),
        epochs=epochs,
        width=width,
        depth=depth,
        lr=lr,
        batch_size=batch_size,
        continuous=None if continuous is None else list(continuous),
        activation="softplus",
    )


def _train(system: str, train: dict, **config):
    """Train ``make_config(system, **config)`` on ``train`` silently (no progress, no validation), a
    passive joint's loss weight floored at :data:`learners.metrics.PASSIVE_VAR_FLOOR`; returns
    ``(model, history)``."""
    from learners.metrics import PASSIVE_VAR_FLOOR
    from learners.training import Trainer, make_config

    cfg = make_config(system, progress=False, val_every=0, tau_var_floor=PASSIVE_VAR_FLOOR, **config)
    trainer = Trainer(cfg, {k: np.ascontiguousarray(v) for k, v in train.items()})
    hist = trainer.run()
    return trainer.model, hist
