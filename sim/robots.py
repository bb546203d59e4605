"""The target robots: parameters (one place per robot, each constant with unit and source) and their
Newton ``ModelBuilder`` constructions.

Every builder returns a single-articulation :class:`newton.ModelBuilder`; :mod:`sim.newton_system`
replicates it to evaluate a batch of states in one launch. Newton and Warp are imported by the
builders, not by this module: the parameters and :data:`ROBOTS` are plain Python and numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import newton
    import warp as wp

INF = float("inf")


@dataclass(frozen=True)
class RobotSpec:
    """Metadata of a robot next to its Newton builder.

    Attributes:
        name: registry name.
        joint_names: one per degree of freedom.
        q_limits: ``[n, 2]`` lower/upper joint limits (rad or m; ``±inf`` for continuous joints).
        qd_limits: ``[n]`` velocity limits (rad/s or m/s) used for data-set ranges and safety.
        tau_limits: ``[n]`` torque/force limits (N·m or N); 0 for unactuated joints.
        actuated: ``[n]`` which joints have an actuator.
        continuous: ``[n]`` which joints are continuous (angles wrap; sin/cos features apply).
        damping: ``[n]`` viscous joint damping (N·m·s/rad or N·s/m), tau_f = -damping * qd.
        gravity: magnitude of gravity (m/s²) used by the builder.
        build: returns a single-articulation ``newton.ModelBuilder``.
    """

    name: str
    joint_names: tuple[str, ...]
    q_limits: np.ndarray
    qd_limits: np.ndarray
    tau_limits: np.ndarray
    actuated: np.ndarray
    continuous: np.ndarray
    damping: np.ndarray
    gravity: float
    build: Callable[[], newton.ModelBuilder]

    @property
    def n_dof(self) -> int:
        return len(self.joint_names)


def _rot_inertia(ixx: float, iyy: float, izz: float) -> wp.mat33:
    import warp as wp

    return wp.mat33(ixx, 0.0, 0.0, 0.0, iyy, 0.0, 0.0, 0.0, izz)


# --------------------------------------------------------------------------------------------------
# pendulum2: the paper's 2-link pendulum (vertical x-y plane, joints about z, gravity along -y).
# The reference data fixes only H(q) and V(q) (see sim/data/README.md):
#   H11 = 1.372729 + cos q2, H12 = 0.517615 + 0.5 cos q2, H22 = 0.517615,
#   V = 2.625 sin q1 + 1.5 sin(q1 + q2).
# Masses, lengths and gravity cannot be separated from these; we choose l1 = 1 m, which fixes
# gravity to 3 m/s² (m2 r2 g = 1.5 and m2 l1 r2 = 0.5), and the rest as below. Exact in closed form.
# --------------------------------------------------------------------------------------------------
P2_GRAVITY = 3.0  # m/s², chosen so that l1 = 1 m (see above)
P2_L1 = 1.0  # m, joint 1 to joint 2 (chosen)
P2_M1 = 0.75  # kg, link 1 mass (chosen; m1 r1 = 0.375 kg·m from V's first coefficient)
P2_R1 = 0.5  # m, link 1 COM from joint 1 (chosen)
P2_I1 = 0.167614  # kg·m², link 1 inertia about its COM (from H11's constant term)
P2_M2 = 0.5  # kg, link 2 mass (m2 r2 = 0.5 kg·m from the cos q2 coefficient with l1 = 1)
P2_R2 = 1.0  # m, link 2 COM from joint 2
P2_I2 = 0.017615  # kg·m², link 2 inertia about its COM (H22 = I2 + m2 r2² = 0.517615)
P2_QD_RANGE = (6.0, 14.0)  # rad/s, uniform-set velocity range (covers the test trajectories' 5.3, 13.0)
P2_TAU_RANGE = (5.0, 3.0)  # N·m, uniform-set torque range (covers max gravity 4.125, 1.5 N·m)


def _build_pendulum2() -> newton.ModelBuilder:
    import newton
    import warp as wp

    b = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=(0.0, -P2_GRAVITY, 0.0))
    # planar motion about z: only Izz matters; Ixx = Iyy = Izz keeps the tensor physically valid
    link1 = b.add_link(com=wp.vec3(P2_R1, 0.0, 0.0), mass=P2_M1, inertia=_rot_inertia(P2_I1, P2_I1, P2_I1))
    j1 = b.add_joint_revolute(-1, link1, axis=newton.Axis.Z, armature=0.0, label="q1")
    link2 = b.add_link(com=wp.vec3(P2_R2, 0.0, 0.0), mass=P2_M2, inertia=_rot_inertia(P2_I2, P2_I2, P2_I2))
    j2 = b.add_joint_revolute(
        link1,
        link2,
        parent_xform=wp.transform(wp.vec3(P2_L1, 0.0, 0.0), wp.quat_identity()),
        axis=newton.Axis.Z,
        armature=0.0,
        label="q2",
    )
    b.add_articulation([j1, j2], label="pendulum2")
    return b


PENDULUM2 = RobotSpec(
    name="pendulum2",
    joint_names=("q1", "q2"),
    q_limits=np.array([[-INF, INF], [-INF, INF]]),
    qd_limits=np.array(P2_QD_RANGE),
    tau_limits=np.array(P2_TAU_RANGE),
    actuated=np.array([True, True]),
    continuous=np.array([True, True]),
    damping=np.zeros(2),
    gravity=P2_GRAVITY,
    build=_build_pendulum2,
)

# --------------------------------------------------------------------------------------------------
# cartpole: Quanser IP02 linear cart with the long pendulum (Quanser IP02 / SRV02 user manuals).
# q = (x, theta); x along world +x, theta = 0 hanging down, rotation about -y so that the pole's
# COM is at (x + l sin theta, 0, -l cos theta). Gravity along -z.
# --------------------------------------------------------------------------------------------------
CP_GRAVITY = 9.81  # m/s²
CP_CART_MASS = 0.38  # kg, IP02 cart body (Quanser IP02 user manual, Mc)
CP_EQ_MASS = 0.513  # kg, cart plus the motor's reflected rotor inertia (equivalent mass)
CP_ARMATURE = CP_EQ_MASS - CP_CART_MASS  # kg, reflected inertia as prismatic armature (0.133 kg)
CP_POLE_MASS = 0.23  # kg, long pendulum (Quanser IP02 manual, Mp)
CP_POLE_HALF = 0.3205  # m, pivot to pole COM (half of the 0.641 m long pendulum)
CP_POLE_INERTIA = CP_POLE_MASS * (2 * CP_POLE_HALF) ** 2 / 12.0  # kg·m², rod about its COM
CP_TRACK = 0.407  # m, usable half track length (IP02 manual)
CP_DAMP_CART = 5.4  # N·s/m, equivalent viscous damping at the cart (IP02 manual, Beq)
CP_DAMP_POLE = 0.0024  # N·m·s/rad, pendulum viscous damping (IP02 manual, Bp)
CP_FORCE_LIMIT = 25.7  # N, stall force at ±24 V: eta_g Kg eta_m Kt V / (Rm r_mp), IP02 manual values
CP_QD_RANGE = (2.0, 15.0)  # m/s, rad/s: data-set and safety velocity range (chosen)


def _build_cartpole() -> newton.ModelBuilder:
    import newton
    import warp as wp

    b = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, -CP_GRAVITY))
    cart = b.add_link(mass=CP_CART_MASS, inertia=_rot_inertia(1e-3, 1e-3, 1e-3))
    jx = b.add_joint_prismatic(-1, cart, axis=newton.Axis.X, armature=CP_ARMATURE, label="x")
    pole = b.add_link(
        com=wp.vec3(0.0, 0.0, -CP_POLE_HALF),
        mass=CP_POLE_MASS,
        # rotation only about the joint axis: the axial term is immaterial (kept valid for Newton)
        inertia=_rot_inertia(CP_POLE_INERTIA, CP_POLE_INERTIA, 1e-3 * CP_POLE_INERTIA),
    )
    jt = b.add_joint_revolute(cart, pole, axis=wp.vec3(0.0, -1.0, 0.0), armature=0.0, label="theta")
    b.add_articulation([jx, jt], label="cartpole")
    return b


CARTPOLE = RobotSpec(
    name="cartpole",
    joint_names=("x", "theta"),
    q_limits=np.array([[-CP_TRACK, CP_TRACK], [-INF, INF]]),
    qd_limits=np.array(CP_QD_RANGE),
    tau_limits=np.array([CP_FORCE_LIMIT, 0.0]),
    actuated=np.array([True, False]),
    continuous=np.array([False, True]),
    damping=np.array([CP_DAMP_CART, CP_DAMP_POLE]),
    gravity=CP_GRAVITY,
    build=_build_cartpole,
)

# --------------------------------------------------------------------------------------------------
# furuta: Quanser QUBE-Servo 2 rotary pendulum (QUBE-Servo 2 user manual / courseware model).
# q = (theta, alpha): arm about world z; pendulum about the arm's axis at its tip; alpha = 0 hanging
# down. As in Quanser's model, the arm's inertia about the motor axis is m_r L_r² / 12 and the
# pendulum hangs at distance L_r from the axis.
# --------------------------------------------------------------------------------------------------
FU_GRAVITY = 9.81  # m/s²
FU_ARM_MASS = 0.095  # kg, rotary arm (QUBE-Servo 2 manual, mr)
FU_ARM_LENGTH = 0.085  # m, rotary arm (QUBE-Servo 2 manual, Lr)
FU_ARM_INERTIA = FU_ARM_MASS * FU_ARM_LENGTH**2 / 12.0  # kg·m², Jr = mr Lr²/12 (Quanser model)
FU_PEND_MASS = 0.024  # kg, pendulum (QUBE-Servo 2 manual, mp)
FU_PEND_LENGTH = 0.129  # m, pendulum (QUBE-Servo 2 manual, Lp); COM at Lp/2
FU_PEND_INERTIA = FU_PEND_MASS * FU_PEND_LENGTH**2 / 12.0  # kg·m², Jp = mp Lp²/12 about its COM
FU_PEND_RADIUS = 4.75e-3  # m, pendulum rod radius (chosen: 9.5 mm rod) for its axial inertia
FU_PEND_AXIAL = FU_PEND_MASS * FU_PEND_RADIUS**2 / 2.0  # kg·m², about the rod's own axis
FU_DAMP_ARM = 5e-6  # N·m·s/rad, arm viscous damping (Quanser model, Dr)
FU_DAMP_PEND = 1e-6  # N·m·s/rad, pendulum viscous damping (Quanser model, Dp)
FU_TORQUE_LIMIT = 0.042 * 5.0 / 8.4  # N·m, motor stall torque km V / Rm at ±5 V (QUBE manual)
FU_ARM_LIMIT = 2.3  # rad, arm range before the cable/enclosure (≈ ±130°, chosen as in IAS setups)
FU_QD_RANGE = (20.0, 40.0)  # rad/s, data-set and safety velocity range (chosen)


def _build_furuta() -> newton.ModelBuilder:
    import newton
    import warp as wp

    b = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, -FU_GRAVITY))
    # the arm rod lies along its body x; only Izz matters (rotation about the vertical axis); a
    # small Ixx keeps the tensor inside Newton's validity bounds without changing the dynamics
    arm_ixx = 1e-3 * FU_ARM_INERTIA
    arm = b.add_link(mass=FU_ARM_MASS, inertia=_rot_inertia(arm_ixx, FU_ARM_INERTIA, FU_ARM_INERTIA))
    jt = b.add_joint_revolute(-1, arm, axis=newton.Axis.Z, armature=0.0, label="theta")
    # pendulum rod hangs along its body -z (axial inertia FU_PEND_AXIAL, enters H11 as Ia cos² alpha)
    pend = b.add_link(
        com=wp.vec3(0.0, 0.0, -FU_PEND_LENGTH / 2.0),
        mass=FU_PEND_MASS,
        inertia=_rot_inertia(FU_PEND_INERTIA, FU_PEND_INERTIA, FU_PEND_AXIAL),
    )
    ja = b.add_joint_revolute(
        arm,
        pend,
        parent_xform=wp.transform(wp.vec3(FU_ARM_LENGTH, 0.0, 0.0), wp.quat_identity()),
        axis=newton.Axis.X,
        armature=0.0,
        label="alpha",
    )
    b.add_articulation([jt, ja], label="furuta")
    return b


FURUTA = RobotSpec(
    name="furuta",
    joint_names=("theta", "alpha"),
    q_limits=np.array([[-FU_ARM_LIMIT, FU_ARM_LIMIT], [-INF, INF]]),
    qd_limits=np.array(FU_QD_RANGE),
    tau_limits=np.array([FU_TORQUE_LIMIT, 0.0]),
    actuated=np.array([True, False]),
    continuous=np.array([False, True]),
    damping=np.array([FU_DAMP_ARM, FU_DAMP_PEND]),
    gravity=FU_GRAVITY,
    build=_build_furuta,
)

# --------------------------------------------------------------------------------------------------
# wam4: the first four joints of the Barrett WAM. Inertial values from libbarrett's wam4.conf
# (mass kg, COM m and inertia kg·m² about the COM, both in DH frame i — the frame after joint i's
# transform); used as listed, no parallel-axis shift. DH (libbarrett): a, d, alpha per joint with
# T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). Gravity 9.81 m/s² along -z of frame 0.
# --------------------------------------------------------------------------------------------------
WAM_GRAVITY = 9.81  # m/s²
WAM_DH_A = (0.0, 0.0, 0.045, -0.045)  # m (libbarrett wam4.conf)
WAM_DH_D = (0.0, 0.0, 0.55, 0.0)  # m (libbarrett wam4.conf)
WAM_DH_ALPHA = (-math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2)  # rad (libbarrett wam4.conf)
WAM_MASS = (10.7677, 3.8749, 1.8023, 1.0651)  # kg (libbarrett wam4.conf)
WAM_COM = (  # m, in DH frame i (libbarrett wam4.conf)
    (-4.43e-3, 121.89e-3, -0.66e-3),
    (-2.37e-3, 31.06e-3, 15.42e-3),
    (-38.26e-3, 207.51e-3, 0.03e-3),
    (10.95e-3, -0.03e-3, 140.54e-3),
)
WAM_INERTIA = (  # kg·m², about the COM, in DH frame i (libbarrett wam4.conf)
    ((134880.33e-6, -2130.41e-6, -124.85e-6), (-2130.41e-6, 113283.69e-6, 685.55e-6),
     (-124.85e-6, 685.55e-6, 90463.30e-6)),
    ((21409.58e-6, 271.72e-6, 24.61e-6), (271.72e-6, 13778.75e-6, -1819.20e-6),
     (24.61e-6, -1819.20e-6, 15589.06e-6)),
    ((59110.77e-6, -2496.12e-6, 7.38e-6), (-2496.12e-6, 3245.50e-6, -17.67e-6),
     (7.38e-6, -17.67e-6, 59270.43e-6)),
    ((18485.77e-6, 2.19e-6, -1608.68e-6), (2.19e-6, 18916.58e-6, 5.15e-6),
     (-1608.68e-6, 5.15e-6, 1975.17e-6)),
)  # fmt: skip
WAM_Q_LIMITS = ((-2.6, 2.6), (-1.985, 1.985), (-2.8, 2.8), (-0.9, math.pi))  # rad (Barrett WAM manual)
WAM_TAU_LIMITS = (25.0, 20.0, 15.0, 15.0)  # N·m (Barrett WAM manual)
WAM_QD_LIMITS = (3.0, 3.0, 3.0, 3.0)  # rad/s (chosen safety limit for the emulator)


def dh_transform(a: float, d: float, alpha: float) -> wp.transform:
    """The fixed part Tz(d) Tx(a) Rx(alpha) of a DH joint transform, as a Warp transform."""
    import warp as wp

    return wp.transform(wp.vec3(a, 0.0, d), wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), alpha))


def _build_wam4() -> newton.ModelBuilder:
    import newton
    import warp as wp

    b = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, -WAM_GRAVITY))
    parent = -1
    joints = []
    for i in range(4):
        inertia = wp.mat33(*[v for row in WAM_INERTIA[i] for v in row])
        link = b.add_link(com=wp.vec3(*WAM_COM[i]), mass=WAM_MASS[i], inertia=inertia)
        # body i's frame is DH frame i; the joint frame (about z of frame i-1) sits at
        # X_c = (Tz(d) Tx(a) Rx(alpha))^-1 in body i
        fixed = dh_transform(WAM_DH_A[i], WAM_DH_D[i], WAM_DH_ALPHA[i])
        j = b.add_joint_revolute(
            parent,
            link,
            child_xform=wp.transform_inverse(fixed),
            axis=newton.Axis.Z,
            armature=0.0,
            limit_lower=WAM_Q_LIMITS[i][0],
            limit_upper=WAM_Q_LIMITS[i][1],
            label=f"j{i + 1}",
        )
        joints.append(j)
        parent = link
    b.add_articulation(joints, label="wam4")
    return b


WAM4 = RobotSpec(
    name="wam4",
    joint_names=("j1", "j2", "j3", "j4"),
    q_limits=np.array(WAM_Q_LIMITS),
    qd_limits=np.array(WAM_QD_LIMITS),
    tau_limits=np.array(WAM_TAU_LIMITS),
    actuated=np.ones(4, dtype=bool),
    continuous=np.zeros(4, dtype=bool),
    damping=np.zeros(4),
    gravity=WAM_GRAVITY,
    build=_build_wam4,
)

ROBOTS: dict[str, RobotSpec] = {r.name: r for r in (PENDULUM2, CARTPOLE, FURUTA, WAM4)}
