"""The fleet's Newton plant: one Newton model with E replicated worlds, one parameter set per world.

Each world's bodies get the episode's masses, COMs and inertias (and each DoF its armature) from the
episode's rigid-body parameters ``theta`` (:class:`hil_emulator.fleet.FleetHardware`), written into
Newton's per-body arrays; the episode's viscous damping is applied in float64 beside Newton's terms.
Integration as the single-episode emulator integrates Newton (``--plant newton``): RK4 substeps
(:func:`sim.integrate.rk4_step`) on Newton's forward dynamics -- H, c, g from ``eval_fk`` +
``eval_inverse_dynamics_passive`` in float32 for all worlds in one pass, the solve
``H qdd = tau - c - g - D qd`` in float64 -- with the motor law and the stick-slip friction of
:class:`hil_emulator.fleet.FleetPlant`. Newton's float32 puts its trajectories ~1e-6 relative off the
float64 rigid-body plant's (bounded in ``tests/test_hil_fleet.py``).
"""

from __future__ import annotations

import numpy as np

from hil_emulator.blocks import DT
from hil_emulator.fleet import FleetHardware, FleetPlant
from sim.integrate import rk4_step
from sim.kinematic_tree import split_body_params


class NewtonWorlds:
    """E worlds of ``system``'s Newton model with parameters ``theta [E, P]`` of ``tree`` (the
    system's kinematic tree, Newton's body order); ``forward(q, qd, tau) -> qdd`` and ``terms`` on
    ``[E, n]`` float64 arrays."""

    def __init__(self, system, tree, theta: np.ndarray):
        import newton
        import warp as wp

        from sim.newton_options import apply_requested

        apply_requested()
        e, nb, n = theta.shape[0], tree.n_bodies, tree.n_dof
        single = system.spec.build()
        main = newton.ModelBuilder(up_axis=single.up_axis, gravity=tuple(single.gravity))
        main.replicate(single, e)
        self.model = model = main.finalize(device="cpu")
        self.state = model.state()
        bodies, armature, self.damping = tree.split(theta)
        mass, com, inertia = model.body_mass.numpy(), model.body_com.numpy(), model.body_inertia.numpy()
        inv_mass, inv_inertia = model.body_inv_mass.numpy(), model.body_inv_inertia.numpy()
        rows = bodies.reshape(e, nb, -1)
        for w in range(e):
            for b in range(nb):
                m, c, i_c = split_body_params(rows[w, b])
                k = w * nb + b
                mass[k], com[k], inertia[k] = m, c, i_c
                inv_mass[k] = 1.0 / m if m > 0 else 0.0
                inv_inertia[k] = np.linalg.inv(i_c) if m > 0 else 0.0
        for name, x in (
            ("body_mass", mass),
            ("body_com", com),
            ("body_inertia", inertia),
            ("body_inv_mass", inv_mass),
            ("body_inv_inertia", inv_inertia),
        ):
            getattr(model, name).assign(x)
        model.joint_armature.assign(armature.reshape(-1).astype(np.float32))
        self.e, self.n = e, n
        self.n_dof = n
        self.H = wp.zeros((e, n, n), dtype=float, device="cpu")
        self.c = wp.zeros(e * n, dtype=float, device="cpu")
        self.g = wp.zeros(e * n, dtype=float, device="cpu")

    def terms(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H ``[E, n, n]``, c, g ``[E, n]`` (Newton's float32, as float64)."""
        import newton

        st = self.state
        st.joint_q.assign(np.asarray(q, dtype=np.float32).reshape(-1))
        st.joint_qd.assign(np.asarray(qd, dtype=np.float32).reshape(-1))
        newton.eval_fk(self.model, st.joint_q, st.joint_qd, st)
        newton.eval_inverse_dynamics_passive(
            self.model, st, mass_matrix=self.H, gravity_force=self.g, coriolis_force=self.c
        )
        e, n = self.e, self.n
        h = self.H.numpy().astype(np.float64)
        return (
            h,
            self.c.numpy().reshape(e, n).astype(np.float64),
            self.g.numpy().reshape(e, n).astype(np.float64),
        )

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd ``[E, n]`` = H^-1 (tau - c - g - D qd), solved in float64."""
        h, c, g = self.terms(q, qd)
        return np.linalg.solve(h, (tau - c - g - self.damping * qd)[..., None])[..., 0]


class NewtonFleetPlant(FleetPlant):
    """:class:`hil_emulator.fleet.FleetPlant` (the same step: motor law, stick-slip friction, RK4
    substeps) on :class:`NewtonWorlds` instead of the float64 tree kernels."""

    def __init__(self, hw: FleetHardware, system, q0: np.ndarray, qd0: np.ndarray):
        self.hw = hw
        e, n = hw.episodes, hw.n
        self.q0 = np.broadcast_to(np.asarray(q0, dtype=np.float64), (e, n)).copy()
        self.qd0 = np.broadcast_to(np.asarray(qd0, dtype=np.float64), (e, n)).copy()
        self.worlds = NewtonWorlds(system, hw.tree, hw.theta)
        self.reset()

    def _rk4(self, rows: np.ndarray, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """One RK4 substep of episodes ``rows`` (every world is evaluated; the others at their current
        state: a world's numbers do not depend on the others')."""
        h = DT / self.hw.substeps
        if len(rows) == self.hw.episodes:
            return rk4_step(self.worlds, q, qd, tau, h)
        return rk4_step(_WorldRows(self.worlds, rows, self.q, self.qd), q, qd, tau, h)

    def forward(self, rows: np.ndarray, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(qdd [k, n], H^-1 [k, n, n])`` of episodes ``rows`` (every world is evaluated; the others
        at their current state)."""
        qf, qdf, tf = self.q.copy(), self.qd.copy(), np.zeros_like(self.q)
        qf[rows], qdf[rows], tf[rows] = q, qd, tau
        h, c, g = self.worlds.terms(qf, qdf)
        rhs = tf - c - g - self.worlds.damping * qdf
        qdd = np.linalg.solve(h, rhs[..., None])[..., 0]
        return qdd[rows], np.linalg.inv(h[rows])


class _WorldRows:
    """The worlds ``rows`` of :class:`NewtonWorlds` as a model of ``[k, n]`` states (``forward``), the
    other worlds held at ``(q, qd) [E, n]`` with zero torque."""

    def __init__(self, worlds: NewtonWorlds, rows: np.ndarray, q: np.ndarray, qd: np.ndarray):
        self.worlds, self.rows, self.q, self.qd = worlds, rows, q, qd
        self.n_dof = worlds.n_dof

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        qf, qdf, tf = self.q.copy(), self.qd.copy(), np.zeros_like(self.q)
        qf[self.rows], qdf[self.rows], tf[self.rows] = q, qd, tau
        return self.worlds.forward(qf, qdf, tf)[self.rows]
