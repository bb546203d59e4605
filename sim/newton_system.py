"""Ground-truth rigid-body dynamics of a robot, computed by Newton, batched over numpy arrays.

A :class:`NewtonSystem` replicates one articulation ``K`` times (``K`` a power of two up to
``chunk``) and evaluates a batch of states chunk by chunk with Newton's
``eval_fk`` + ``eval_inverse_dynamics_passive`` (mass matrix H, Coriolis c = C(q, qd) qd, gravity
g = dV/dq). Newton computes in float32; results are returned as float64 (≈1e-6 relative error).

Viscous joint damping (``spec.damping``) is part of the system when ``damping=True``:
``tau = H qdd + c + g + D qd``. ``mass_matrix``, ``coriolis``, ``gravity`` and ``energy`` are the
rigid-body terms alone.

Integration (:meth:`NewtonSystem.simulate`): classical RK4 in float64 on Newton's forward dynamics,
torque held constant over each step (zero-order hold), ``substeps`` RK4 steps per step. At 2 ms
without damping or torque it conserves energy to the float32 noise floor of Newton's accelerations
(measured by ``tests/test_sim_physics.py``; drift per system is in the closing note of issue 2).
Newton's own first-order solvers drift far more at 2 ms and are not used for ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from sim.integrate import check_batch, rollout_rk4
from sim.newton_options import apply_requested
from sim.robots import RobotSpec

if TYPE_CHECKING:
    import newton

_DEVICE = "cpu"


@dataclass
class _Replica:
    """A Newton model with ``k`` copies of the articulation and its evaluation (buffers included)."""

    k: int
    terms: PassiveTerms
    body_com: np.ndarray  # [k * bodies, 3]
    body_mass: np.ndarray  # [k * bodies]
    gravity: np.ndarray  # [3]


class PassiveTerms:
    """Newton's ``eval_fk`` + ``eval_inverse_dynamics_passive`` of ``model`` on fixed buffers: the mass
    matrix ``H``, gravity ``g`` and (``run(with_coriolis=True)``) Coriolis ``c`` at the joint state in
    ``state.joint_q`` / ``joint_qd`` (write it through the numpy views ``q``, ``qd``), and ``state.body_q``.

    The first run of each kind runs the launches (compiling Newton's modules if needed) and captures
    them into a Warp CPU graph; later runs replay the graph. Newton issues ~18 kernel launches per
    evaluation, and on the CPU their Python launch cost is more than the kernels' own: replaying a
    furuta evaluation of 512 worlds takes 0.95 ms against 2.1 ms (AMD EPYC), with the same bits. The
    scratch Newton allocates in the captured call stays alive with the graph (Warp's CPU capture holds
    every array it records).

    With ``masked``, only the articulations selected in ``mask`` (a numpy view of a bool array
    ``[articulation_count]``, all True at first) are evaluated; the others' outputs are zero and their
    ``body_q`` is left as it was (Newton's ``mask``; its values may change between replays)."""

    def __init__(
        self, model: newton.Model, state: newton.State, H: wp.array, g: wp.array, c: wp.array, masked=False
    ):
        self.model, self.state, self.H, self.g, self.c = model, state, H, g, c
        self.q, self.qd = state.joint_q.numpy(), state.joint_qd.numpy()  # views (CPU)
        self._mask = wp.ones(model.articulation_count, dtype=wp.bool, device=model.device) if masked else None
        self.mask = None if self._mask is None else self._mask.numpy()
        self._graphs: dict[bool, object] = {}

    def _launch(self, with_coriolis: bool) -> None:
        import newton

        st = self.state
        newton.eval_fk(self.model, st.joint_q, st.joint_qd, st, mask=self._mask)
        newton.eval_inverse_dynamics_passive(
            self.model,
            st,
            mass_matrix=self.H,
            gravity_force=self.g,
            coriolis_force=self.c if with_coriolis else None,
            mask=self._mask,
        )

    def run(self, with_coriolis: bool = True) -> None:
        graph = self._graphs.get(with_coriolis)
        if graph is None:
            from warp_kernels.replay import capture_graph

            self._launch(with_coriolis)
            self._graphs[with_coriolis] = capture_graph(
                self.model.device, lambda: self._launch(with_coriolis)
            )
            return
        wp.capture_launch(graph)


def _quat_rotate(qxyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [N, 3]`` by unit quaternions ``[N, 4]`` (x, y, z, w)."""
    u, w = qxyzw[:, :3], qxyzw[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


class NewtonSystem:
    """A robot's exact dynamics via Newton; implements :class:`sim.protocol.DynamicsModel`.

    Args:
        spec: the robot (see :mod:`sim.robots`).
        damping: include viscous joint damping in ``forward``/``inverse``/``simulate``.
        chunk: largest number of articulation copies evaluated in one Newton launch.
    """

    def __init__(self, spec: RobotSpec, damping: bool = True, chunk: int = 1024) -> None:
        self.spec = spec
        self.name = spec.name
        self.n_dof = spec.n_dof
        self.joint_names = spec.joint_names
        self.q_limits = spec.q_limits
        self.qd_limits = spec.qd_limits
        self.tau_limits = spec.tau_limits
        self.actuated = spec.actuated
        self.continuous = spec.continuous
        self.damping = spec.damping.copy() if damping else np.zeros(spec.n_dof)
        self.chunk = chunk
        self._replicas: dict[int, _Replica] = {}

    def __repr__(self) -> str:
        return f"NewtonSystem({self.name!r}, n_dof={self.n_dof}, damping={bool(self.damping.any())})"

    def with_damping(self, damping: bool) -> NewtonSystem:
        """The same robot with damping switched on or off (shares the compiled Newton models)."""
        other = NewtonSystem(self.spec, damping=damping, chunk=self.chunk)
        other._replicas = self._replicas
        return other

    def analytic(self):
        """A closed-form numpy model of this robot (validated against Newton), or None where there is
        none: wam4, and every robot file (even one named like a registered robot)."""
        from sim.analytic import analytic_model
        from sim.robots import ROBOTS

        if ROBOTS.get(self.name) is not self.spec:
            return None
        return analytic_model(self.name, damping=bool(self.damping.any()))

    # ------------------------------------------------------------------ Newton evaluation
    def _replica(self, k: int) -> _Replica:
        if k not in self._replicas:
            # Newton is imported here, at the first evaluation: a process that uses only the robot's
            # metadata or its rigid-body model (sim.tree_cache) never pays for the import (~3-5 s)
            apply_requested()  # forward-only Newton modules, if this process asked (sim.newton_options)
            import newton

            single = self.spec.build()
            main = newton.ModelBuilder(up_axis=single.up_axis, gravity=tuple(single.gravity))
            main.replicate(single, k)
            model = main.finalize(device=_DEVICE)
            n = self.n_dof
            if model.joint_dof_count != k * n or model.joint_coord_count != k * n:
                raise ValueError(f"{self.name}: only 1-DoF joints with one coordinate are supported")
            H = wp.zeros((k, n, n), dtype=float, device=_DEVICE)
            c = wp.zeros(k * n, dtype=float, device=_DEVICE)
            g = wp.zeros(k * n, dtype=float, device=_DEVICE)
            self._replicas[k] = _Replica(
                k=k,
                terms=PassiveTerms(model, model.state(), H, g, c),
                body_com=model.body_com.numpy().astype(np.float64),
                body_mass=model.body_mass.numpy().astype(np.float64),
                gravity=np.asarray(model.gravity.numpy(), dtype=np.float64).reshape(-1, 3)[0],
            )
        return self._replicas[k]

    def _eval_chunk(self, q: np.ndarray, qd: np.ndarray | None, want_energy: bool) -> dict[str, np.ndarray]:
        b, n = q.shape
        k = min(self.chunk, 1 << max(0, (b - 1).bit_length()))
        r = self._replica(k)
        t = r.terms
        t.q[: b * n] = q.reshape(-1)
        t.q[b * n :] = 0.0
        t.qd[: b * n] = 0.0 if qd is None else qd.reshape(-1)
        t.qd[b * n :] = 0.0
        t.run(with_coriolis=qd is not None)
        out = {
            "H": t.H.numpy()[:b].astype(np.float64),
            "g": t.g.numpy().reshape(k, n)[:b].astype(np.float64),
        }
        if qd is not None:
            out["c"] = t.c.numpy().reshape(k, n)[:b].astype(np.float64)
        if want_energy:
            body_q = t.state.body_q.numpy().astype(np.float64)
            com_w = body_q[:, :3] + _quat_rotate(body_q[:, 3:], r.body_com)
            v = -(r.body_mass * (com_w @ r.gravity)).reshape(k, -1).sum(axis=1)
            out["V"] = v[:b]
        return out

    def _evaluate(self, q: np.ndarray, qd: np.ndarray | None = None, want_energy: bool = False):
        parts = [
            self._eval_chunk(
                q[i : i + self.chunk], None if qd is None else qd[i : i + self.chunk], want_energy
            )
            for i in range(0, q.shape[0], self.chunk)
        ]
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    # ------------------------------------------------------------------ DynamicsModel
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """H(q) ``[B, n, n]`` (kg·m², kg·m or kg by joint types), armature included."""
        q = check_batch("q", q, self.n_dof)
        return self._evaluate(q)["H"]

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) = dV/dq ``[B, n]`` (N·m or N)."""
        q = check_batch("q", q, self.n_dof)
        return self._evaluate(q)["g"]

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """c(q, qd) = C(q, qd) qd ``[B, n]`` (N·m or N)."""
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        return self._evaluate(q, qd)["c"]

    def friction(self, qd: np.ndarray) -> np.ndarray:
        """Viscous damping torque D qd ``[B, n]`` (opposes motion when subtracted from tau)."""
        return qd * self.damping

    def terms(self, q: np.ndarray, qd: np.ndarray) -> dict[str, np.ndarray]:
        """H ``[B,n,n]``, c ``[B,n]``, g ``[B,n]`` in one Newton evaluation."""
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        return self._evaluate(q, qd)

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd = H^-1 (tau - c - g - D qd) ``[B, n]`` (Cholesky solve in float64)."""
        tau = check_batch("tau", tau, self.n_dof, like=q)
        t = self.terms(q, qd)
        rhs = tau - t["c"] - t["g"] - self.friction(qd)
        return np.linalg.solve(t["H"], rhs[..., None])[..., 0]

    def inverse(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """tau = H qdd + c + g + D qd ``[B, n]``."""
        qdd = check_batch("qdd", qdd, self.n_dof, like=q)
        t = self.terms(q, qd)
        return np.einsum("bij,bj->bi", t["H"], qdd) + t["c"] + t["g"] + self.friction(qd)

    def energy(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kinetic T = ½ qdᵀ H qd and potential V (J), each ``[B]``; V = Σ -m_i g·x_com,i."""
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        e = self._evaluate(q, None, want_energy=True)
        kinetic = 0.5 * np.einsum("bi,bij,bj->b", qd, e["H"], qd)
        return kinetic, e["V"]

    # ------------------------------------------------------------------ integration
    def simulate(
        self, q0: np.ndarray, qd0: np.ndarray, tau: np.ndarray, dt: float, substeps: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate the ground truth with RK4, torque held per step.

        Args:
            q0, qd0: ``[B, n]`` initial state.
            tau: ``[B, T, n]`` torque per step (N·m / N).
            dt: step (s); ``substeps`` RK4 steps of ``dt / substeps`` each.

        Returns:
            ``(q, qd)``, each ``[B, T + 1, n]`` (index 0 is the initial state).

        Raises:
            DivergenceError: if the state becomes non-finite (names the step).
        """
        return rollout_rk4(self, q0, qd0, tau, dt, substeps)
