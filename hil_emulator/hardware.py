"""The emulated hardware of each system (its blocks) and the controllers that run on it.

:func:`default_hardware` builds the blocks of one system (encoder, sensor link, actuator, stick-slip
friction, safety; :mod:`hil_emulator.blocks`) with the published Quanser / Barrett values;
:func:`make_controller` the energy swing-up, the inverse-dynamics tracker or the zero controller on
a DynamicsModel, inverting the hardware's nominal motor law.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil_emulator.blocks import Actuator, Encoder, Safety, SensorLink, StickSlipFriction, counts_per_rev
from hil_emulator.controllers import (
    CARTPOLE_GAINS,
    FURUTA_GAINS,
    CosineReference,
    EnergySwingUpController,
    InverseDynamicsController,
    ZeroController,
    wam_reference,
)
from hil_emulator.errors import HilConfigError

CONTROLLERS = ("energy", "id", "zero")
QUANSER = ("furuta", "cartpole")
# The inverse-dynamics reference and gains of a fully actuated robot without its own (pendulum2, files):
REF_AMPLITUDE = 0.5  # rad or m, at most; and at most REF_RANGE_FRACTION of a limited joint's range
REF_RANGE_FRACTION = 0.25
REF_FREQ_HZ = (0.2, 0.07)  # joint j at 0.2 + 0.07 j Hz (distinct frequencies, as the WAM's)
REF_CHIRP_HZ_PER_S = 0.01
ID_BANDWIDTH_RAD_S = 15.0  # PD bandwidth: Kp = H_jj w^2, Kd = 2 zeta H_jj w at the reference centre
ID_DAMPING_RATIO = 1.0


@dataclass
class Hardware:
    """The emulated hardware of one system; see :func:`default_hardware`. ``link`` is the sensor block
    (``encoder`` is its quantiser, ``link.encoder``), ``actuator`` the command path with the motor law
    (``actuator.law``), ``friction`` the plant's stick-slip law (or None), ``safety`` the limits;
    ``substeps``: the plant's RK4 steps per tick. A loop resets every block before an episode."""

    encoder: Encoder
    link: SensorLink
    actuator: Actuator
    friction: StickSlipFriction | None
    safety: Safety
    substeps: int = 2


def default_hardware(
    system,
    *,
    seed: int = 0,
    noise: bool = False,
    sensor_delay_ticks: int = 0,
    drop_prob: float = 0.0,
    jitter_ns: float = 0.0,
    actuator_delay_ticks: int = 0,
    friction: bool = True,
    encoder_counts_per_rev: float | None = None,
    substeps: int | None = None,
) -> Hardware:
    """Hardware blocks for ``system`` (a :class:`sim.newton_system.NewtonSystem`).

    furuta (QUBE-Servo 2): 2048 counts/rev both joints, DC motor +-5 V, 0.05 V dead-band, arm stiction
    F_s = 1.5 mN m (F_c 1.0, v_s 0.1 rad/s), pendulum bearing F_s = 10 uN m.
    cartpole (IP02): 2.275e-5 m/count cart, 4096 counts/rev pendulum, IP02 motor +-24 V, 0.1 V
    dead-band, cart stiction F_s = 1.2 N (F_c 0.8 N, v_s 0.02 m/s), pendulum F_s = 0.1 mN m.
    wam4 / others: ``encoder_counts_per_rev`` (default 4096 x 40, a motor encoder behind ~40:1
    cable drives), torque actuator at ``tau_limits`` with a faulting limit (as libbarrett), joint
    stiction F_s = (1.0, 1.0, 0.5, 0.3) N m (F_c = 0.7 F_s, v_s 0.05 rad/s).
    The friction values are chosen (no published stiction figures); the motor values are Quanser's.
    ``substeps`` (RK4 per tick) defaults to 2 for the Quanser systems, 1 otherwise (Newton plant).
    """
    name = system.name
    n = system.n_dof
    act_j = tuple(int(j) for j in np.flatnonzero(system.actuated))
    if name == "furuta":
        res = np.full(2, counts_per_rev(2048))
        act = Actuator("dc_motor", act_j, n, u_max=5.0, dead_band=0.05, delay_ticks=actuator_delay_ticks)
        fr = StickSlipFriction(F_s=[1.5e-3, 1e-5], F_c=[1.0e-3, 0.7e-5], v_s=[0.1, 0.1], dv=1e-3)
        noise_std = np.array([1e-4, 1e-4])
    elif name == "cartpole":
        res = np.array([2.275e-5, counts_per_rev(4096)])
        act = Actuator("ip02", act_j, n, u_max=24.0, dead_band=0.1, delay_ticks=actuator_delay_ticks)
        fr = StickSlipFriction(F_s=[1.2, 1e-4], F_c=[0.8, 0.7e-4], v_s=[0.02, 0.1], dv=1e-3)
        noise_std = np.array([1e-5, 1e-4])
    else:
        res = np.full(n, counts_per_rev(encoder_counts_per_rev or 4096 * 40))
        lim = np.where(np.isfinite(system.tau_limits), system.tau_limits, 1e9)[list(act_j)]
        act = Actuator("torque", act_j, n, u_max=lim, delay_ticks=actuator_delay_ticks)
        fs = np.resize(np.array([1.0, 1.0, 0.5, 0.3]), n)
        fr = StickSlipFriction(F_s=fs, F_c=0.7 * fs, v_s=np.full(n, 0.05), dv=1e-3)
        noise_std = np.full(n, 1e-5)
    if encoder_counts_per_rev is not None and name in QUANSER:
        res = np.where(system.continuous | (np.arange(n) > 0), counts_per_rev(encoder_counts_per_rev), res)
    enc = Encoder(res, noise_std=noise_std if noise else None, seed=seed)
    link = SensorLink(
        enc, delay_ticks=sensor_delay_ticks, drop_prob=drop_prob, jitter_ns=jitter_ns, seed=seed + 1
    )
    safety = Safety(
        q_limits=np.asarray(system.q_limits, dtype=np.float64),
        qd_limits=np.asarray(system.qd_limits, dtype=np.float64),
        u_limits=act.u_max.copy(),
        stop_on_command_limit=name not in QUANSER,
        joint_names=tuple(system.joint_names),
    )
    if substeps is None:
        substeps = 2 if name in QUANSER else 1
    return Hardware(enc, link, act, fr if friction else None, safety, substeps)


def make_controller(kind: str, model, hardware: Hardware, system_name: str):
    """The controller ``kind`` in :data:`CONTROLLERS` for ``system_name`` on ``hardware``; ``model`` is
    its DynamicsModel (unused by "zero"). Raises HilConfigError for a kind the system cannot run."""
    nominal = hardware.actuator.law  # the controller inverts the nominal motor law
    if kind == "energy":
        gains = {"furuta": FURUTA_GAINS, "cartpole": CARTPOLE_GAINS}.get(system_name)
        if gains is None:
            raise HilConfigError(
                f"the energy swing-up is defined for furuta and cartpole, not {system_name!r}"
            )
        return EnergySwingUpController(model, nominal, gains)
    if kind == "id":
        if system_name == "wam4":
            return InverseDynamicsController(model, nominal, wam_reference())
        if len(hardware.actuator.joints) != hardware.actuator.n or hardware.actuator.kind != "torque":
            raise HilConfigError(
                f"the inverse-dynamics controller needs every joint torque-actuated; {system_name!r} is not"
            )
        ref = joint_reference(hardware.safety.q_limits)
        kp, kd = id_gains(model, ref.center)
        return InverseDynamicsController(model, nominal, ref, kp=kp, kd=kd)
    if kind == "zero":
        return ZeroController(nominal, hardware.actuator.n)
    raise HilConfigError(f"unknown controller {kind!r} ({', '.join(CONTROLLERS)})")


def joint_reference(q_limits: np.ndarray) -> CosineReference:
    """A cosine reference per joint inside ``q_limits`` ``[n, 2]`` (rad or m): centred in a limited
    joint's range (at 0 for an unlimited one), amplitude ``min(REF_AMPLITUDE, REF_RANGE_FRACTION x
    range)``, joint j at ``0.2 + 0.07 j`` Hz with a small chirp (see the module constants)."""
    lim = np.asarray(q_limits, dtype=np.float64)
    limited = np.isfinite(lim).all(1)
    center = 0.5 * np.where(limited[:, None], lim, 0.0).sum(1)  # 0 for an unlimited joint
    amplitude = np.minimum(REF_AMPLITUDE, REF_RANGE_FRACTION * (lim[:, 1] - lim[:, 0]))
    n = lim.shape[0]
    return CosineReference(
        center=center,
        amplitude=amplitude,
        freq_hz=REF_FREQ_HZ[0] + REF_FREQ_HZ[1] * np.arange(n),
        chirp_hz_per_s=np.full(n, REF_CHIRP_HZ_PER_S),
    )


def id_gains(model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PD gains from the model's mass matrix at ``q``: ``Kp = H_jj w^2``, ``Kd = 2 zeta H_jj w`` with
    ``w = ID_BANDWIDTH_RAD_S`` (N m/rad, N m s/rad), so every joint gets the same closed-loop bandwidth."""
    h = np.diagonal(np.asarray(model.mass_matrix(np.asarray(q, dtype=np.float64)[None]))[0]).copy()
    if not (np.isfinite(h).all() and (h > 0).all()):
        raise HilConfigError(f"the model's mass matrix at the reference centre has diagonal {h.tolist()}")
    w = ID_BANDWIDTH_RAD_S
    return h * w * w, 2.0 * ID_DAMPING_RATIO * h * w
