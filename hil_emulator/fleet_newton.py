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
        from sim.newton_system import PassiveTerms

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
        self._terms = PassiveTerms(model, self.state, self.H, self.g, self.c, masked=True)  # (captured)

    def terms(
        self, q: np.ndarray, qd: np.ndarray, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H ``[k, n, n]``, c, g ``[k, n]`` (Newton's float32, as float64) of the worlds ``rows`` at their
        states ``(q, qd) [k, n]`` (all E worlds: None); the other worlds are not evaluated."""
        t = self._terms
        sel = slice(None) if rows is None else rows
        t.q.reshape(self.e, self.n)[sel] = np.asarray(q, dtype=np.float32)
        t.qd.reshape(self.e, self.n)[sel] = np.asarray(qd, dtype=np.float32)
        t.mask[:] = rows is None
        t.mask[sel] = True
        t.run(with_coriolis=True)
        e, n = self.e, self.n
        return (
            self.H.numpy()[sel].astype(np.float64),
            self.c.numpy().reshape(e, n)[sel].astype(np.float64),
            self.g.numpy().reshape(e, n)[sel].astype(np.float64),
        )

    def forward(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, rows: np.ndarray | None = None
    ) -> np.ndarray:
        """qdd ``[k, n]`` = H^-1 (tau - c - g - D qd) of the worlds ``rows`` (all: None) at their
        ``(q, qd, tau) [k, n]``, solved in float64."""
        h, c, g = self.terms(q, qd, rows)
        damping = self.damping if rows is None else self.damping[rows]
        return np.linalg.solve(h, (tau - c - g - damping * qd)[..., None])[..., 0]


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
        """One RK4 substep of episodes ``rows``: their worlds alone are evaluated (Newton's articulation
        mask; a world's numbers do not depend on the others')."""
        h = DT / self.hw.substeps
        if len(rows) == self.hw.episodes:
            return rk4_step(self.worlds, q, qd, tau, h)
        return rk4_step(_WorldRows(self.worlds, rows), q, qd, tau, h)

    def forward(self, rows: np.ndarray, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(qdd [k, n], H^-1 [k, n, n])`` of episodes ``rows`` at ``(q, qd, tau) [k, n]`` (their worlds
        alone are evaluated)."""
        h, c, g = self.worlds.terms(q, qd, rows)
        qdd = np.linalg.solve(h, (tau - c - g - self.worlds.damping[rows] * qd)[..., None])[..., 0]
        return qdd, np.linalg.inv(h)


class _WorldRows:
    """The worlds ``rows`` of :class:`NewtonWorlds` as a model of their ``[k, n]`` states (``forward``;
    the other worlds are not evaluated)."""

    def __init__(self, worlds: NewtonWorlds, rows: np.ndarray):
        self.worlds, self.rows = worlds, rows
        self.n_dof = worlds.n_dof

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return self.worlds.forward(q, qd, tau, self.rows)
