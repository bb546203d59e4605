"""Fast float64 numpy ``DynamicsModel`` views of learned models for the 2 ms control loop.

``model.dynamics(k)`` (one seed, ``[B, n]`` in and out) and ``model.dynamics()`` (all seeds,
``[B, n]`` or ``[S, B, n]`` in, ``[S, B, n]`` out) return the model's own fastest path; each view is a
*snapshot* of the weights at the call (float64 copies): call ``dynamics`` again after more training.

- :class:`WarpDynamics` (``delan-structured``, ``hnn-structured``): one captured Warp call per
  evaluation (:meth:`warp_kernels.structured.StructuredModel.recorded_control`) gives, from one
  network pass per state, the forward model, the inverse model with its parts (H qdd, c, g), H, T
  and V in (q, qd) coordinates. Around it, in float64 numpy: states sharing (q, qd) share one
  evaluation (the inverse is affine in qdd: ``tau = H qdd + c + g``), and the q-only quantities of the
  last evaluation (H, g, V) answer ``energy`` / ``mass_matrix`` / ``gravity`` at the same q without a
  second call -- a controller tick (the energy swing-up: inverse at three accelerations, then the
  energy) costs one call. More than ``MAX_CAPTURED_STATES`` states run the batched kernels directly.
- :class:`FeedForwardDynamics` (``ffnn``): the two networks of one seed in plain numpy (torch costs
  100s of us per call at B = 1); components by "f^-1 at structured points"; no energy.
- :mod:`learners.models.views_blackbox` (``delan-blackbox``, ``hnn-blackbox``): the energy network of
  one seed in numpy with its input derivatives in forward mode (:meth:`NumpyMLP.derivatives`).
- :class:`ActuatedDynamics` (friction / actuator / torque scale around any of them,
  :mod:`learners.models.actuation`): the inner model's view plus the torque scale, the friction law
  (:func:`learners.models.actuation.friction_force`) and the black-box actuator's G(q) in float64.

:class:`NumpyMLP` evaluates one seed of a :class:`learners.nets.StackedMLP` (its fixed input/output
scales included) in numpy.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from learners.errors import EnergyNotAvailableError
from sim.protocol import (
    batched_inverse_at,
    batched_terms_at,
    kinetic_energy_at,
    kinetic_energy_batch,
    protocol_terms,
)

MAX_CAPTURED_STATES = 16  # states per evaluation up to which WarpDynamics replays a captured call


def _f64(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


# ---------------------------------------------------------------------------------------------- numpy nets


def _act(name: str, a: np.ndarray, order: int = 0):
    """``sigma(a)`` (order 0: the value alone, a forward pass's) or ``(sigma, sigma', sigma'')`` of
    :func:`learners.nets.activation_derivs`."""
    if name == "tanh":
        y = np.tanh(a)
    elif name == "softplus":
        y = np.logaddexp(a, 0.0)
    else:  # sigmoid
        y = 0.5 * (1.0 + np.tanh(0.5 * a))
    if order == 0:
        return y
    if name == "tanh":
        d1 = 1.0 - y * y
        d2 = -2.0 * y * d1
    elif name == "softplus":
        d1 = 0.5 * (1.0 + np.tanh(0.5 * a))
        d2 = d1 * (1.0 - d1)
    else:
        d1 = y * (1.0 - y)
        d2 = d1 * (1.0 - 2.0 * y)
    return y, d1, d2


class NumpyMLP:
    """Seed ``seed`` of a :class:`learners.nets.StackedMLP` in float64 numpy: ``x [B, d_in] -> [B, d_out]``
    (``y = net(x / in_scale) * out_scale``, as the torch module)."""

    def __init__(self, net: Any, seed: int):
        last = len(net.weights) - 1
        in_scale, out_scale = (x.detach().double().numpy() for x in (net.in_scale, net.out_scale))
        self.activation = net.activation
        self.layers = []
        for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            w, b = w[seed].detach().double().numpy().copy(), b[seed].detach().double().numpy().copy()
            if k == 0:
                w = w / in_scale[:, None]
            if k == last:
                w, b = w * out_scale[None, :], b * out_scale
            self.layers.append((w, b, k < last))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):  # NaN states (e.g. an unconverged p) give NaN, as in torch
            return self._forward(x)

    def _forward(self, x: np.ndarray) -> np.ndarray:
        h = x
        for w, b, hidden in self.layers:
            h = h @ w + b
            if hidden:
                h = _act(self.activation, h)
        return h

    def derivatives(self, x: np.ndarray, rows: Sequence[int]):
        """``(y [B, o], J [B, o, d], Hr [B, o, r, d])``: values, Jacobian and the Hessian rows ``rows``
        w.r.t. the input, forward mode (as :meth:`learners.nets.StackedMLP.derivatives`)."""
        with np.errstate(invalid="ignore"):  # NaN states give NaN, as in torch
            return self._derivatives(x, list(rows))

    def _derivatives(self, x: np.ndarray, rows: list[int]):
        """:meth:`derivatives` (``rows`` a list)."""
        h, jac, hr = x, None, None
        for w, b, hidden in self.layers:
            a = h @ w + b
            ja = np.broadcast_to(w.T, (x.shape[0], *w.T.shape)) if jac is None else w.T @ jac
            ha = (
                None if hr is None else (w.T @ hr.reshape(*hr.shape[:2], -1)).reshape(*a.shape, *hr.shape[2:])
            )
            if not hidden:
                return a, ja, np.zeros((*a.shape, len(rows), x.shape[1])) if ha is None else ha
            y, d1, d2 = _act(self.activation, a, 2)
            hn = d2[..., None, None] * ja[..., rows][..., :, None] * ja[..., None, :]
            hr = hn if ha is None else hn + d1[..., None, None] * ha
            jac = d1[..., None] * ja
            h = y
        raise AssertionError("unreachable: the last layer returns")


def features(q: np.ndarray, continuous: Sequence[bool], jacobian: bool = False):
    """``z(q) [B, m]`` of :class:`learners.nets.FeatureTransform` (``cos q_i, sin q_i`` for a continuous
    joint, ``q_i`` otherwise) and, with ``jacobian``, ``dz/dq [B, m, n]``."""
    cols, jac = [], []
    b, n = q.shape
    for i, cont in enumerate(continuous):
        e = np.zeros((b, n))
        if cont:
            c, s = np.cos(q[:, i]), np.sin(q[:, i])
            cols += [c, s]
            if jacobian:
                e2 = e.copy()
                e[:, i], e2[:, i] = -s, c
                jac += [e, e2]
        else:
            cols.append(q[:, i])
            if jacobian:
                e[:, i] = 1.0
                jac.append(e)
    z = np.stack(cols, -1)
    return (z, np.stack(jac, -2)) if jacobian else z


# ---------------------------------------------------------------------------------------------- Warp


def _same_rows(x: np.ndarray) -> bool:
    """Whether every state of ``x [S, B, n]`` equals the first of its seed (pure Python: B is small)."""
    return all(r == rows[0] for rows in x.tolist() for r in rows)


@dataclass
class _Captured:
    """A captured control call and numpy views of its buffers ([S, B, ...])."""

    call: Any
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    out: list[np.ndarray]  # qdd, H qdd, c, g, tau, H, T, V
    flat: np.ndarray  # the inputs q, qd, qdd, tau as one flat view [4 S B n]
    flat_out: np.ndarray  # the outputs as one flat view (ControlCall.out_buffer)
    stats: np.ndarray | None = None  # ControlCall.seed_stats (all seeds, B = 1)
    zero: list[bool] = field(default_factory=lambda: [True, True])  # qdd, tau buffers hold zeros

    def __post_init__(self) -> None:
        # one state (B = 1): struct reads and writes of the raw buffers (~1 us less per tick than
        # numpy item assignment and slicing, a tenth of the controller's budget)
        m = self.q.size  # S B n floats per input
        self.in_mv, self.out_mv = memoryview(self.flat), memoryview(self.flat_out)
        self.pack2, self.pack3 = struct.Struct(f"{2 * m}d"), struct.Struct(f"{3 * m}d")
        self.unpack_out = struct.Struct(f"{self.flat_out.size}d")
        if self.stats is not None:
            self.stats_mv, self.unpack_stats = memoryview(self.stats), struct.Struct(f"{self.stats.size}d")

    def load_one(self, q: list[float], qd: list[float], qdd: list[float] | None, zeros: list[float]) -> None:
        """Write one state (n floats each; qdd None: zero; tau zero) for every seed of a B = 1 call:
        one struct write of the consecutive q, qd, qdd blocks of the flat inputs (``zeros``: n zeros)."""
        s = self.q.shape[0]
        if not self.zero[1]:  # a batched call left a tau: the forward output is at tau = 0 here
            self.tau[...] = 0.0
            self.zero[1] = True
        if qdd is not None:
            self.pack3.pack_into(self.in_mv, 0, *(q * s), *(qd * s), *(qdd * s))
        elif self.zero[0]:
            self.pack2.pack_into(self.in_mv, 0, *(q * s), *(qd * s))
        else:  # clear qdd
            self.pack3.pack_into(self.in_mv, 0, *(q * s), *(qd * s), *(zeros * s))
        self.zero[0] = qdd is None

    def load(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None, tau: np.ndarray | None) -> None:
        """Write the inputs (None: zero, written only if the buffer does not hold zeros already)."""
        self.q[...] = q
        self.qd[...] = qd
        for k, (buf, x) in enumerate(((self.qdd, qdd), (self.tau, tau))):
            if x is not None:
                buf[...] = x
            elif not self.zero[k]:
                buf[...] = 0.0
            self.zero[k] = x is None


class WarpDynamics:
    """Seed ``seed_index`` (or every seed: None) of a structured DeLaN / HNN as a float64 numpy
    DynamicsModel on the Warp control call (module docstring). ``n_dof`` joints; SI units.

    Beyond the protocol: :meth:`decomposition` (``H qdd, c, g``) and :meth:`terms` (every quantity
    of one evaluation)."""

    def __init__(self, model: Any, seed_index: int | None = None):
        import warp as wp

        from warp_kernels.spec import param_names
        from warp_kernels.structured import StructuredModel

        if seed_index is not None and not -model.S <= seed_index < model.S:
            raise IndexError(f"seed index {seed_index} out of range for {model.S} seeds")
        ref = model.ref
        sel = slice(None) if seed_index is None else [seed_index % model.S]
        wp.init()
        params = {
            k: wp.array(ref.params[k].detach()[sel].double().contiguous().numpy(), dtype=wp.float64)
            for k in param_names(ref.spec)
        }
        self.kind = "hamiltonian" if model.coords == "p" else "lagrangian"
        self.warp_model = StructuredModel(ref.spec, params, self.kind, constant_weights=True)  # a copy
        self.n_dof = model.n_dof
        self.name = model.name
        self.single = seed_index is not None
        self.n_seeds = self.warp_model.n_seeds
        self._captured: dict[int, _Captured] = {}
        self._bigs: dict[int, tuple] = {}  # padded batch size -> buffers (_big)
        self._last: tuple[list, list[np.ndarray]] | None = None  # (q rows, outputs) of the last evaluation
        self._zeros = [0.0] * self.n_dof
        self.prepare(1)

    def prepare(self, *n_states: int) -> None:
        """Record the calls for these batch sizes now (B = 1, a controller's, at construction; on the
        CPU the launches are replayed directly, :mod:`warp_kernels.replay`, so any thread may record)."""
        for b in n_states:
            if not 1 <= b <= MAX_CAPTURED_STATES:
                raise ValueError(f"captured calls take 1..{MAX_CAPTURED_STATES} states, not {b}")
            self._capture(int(b))

    # ---- evaluation --------------------------------------------------------------------------
    def _states(self, x: Any) -> np.ndarray:
        """``[1, B, n]`` (broadcast to every seed where written) or, all seeds, ``[S, B, n]`` float64."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 2 and x.shape[1] == self.n_dof:
            return x[None]
        if x.ndim == 3 and not self.single and x.shape[0] == self.n_seeds and x.shape[2] == self.n_dof:
            return x
        want = "[B, n]" if self.single else "[B, n] or [S, B, n]"
        raise ValueError(f"expected a {want} array with n = {self.n_dof}, got shape {x.shape}")

    def _capture(self, b: int) -> _Captured:
        if b not in self._captured:
            stats = b == 1 and not self.single and self.n_seeds >= 2  # an ensemble's tick
            call = self.warp_model.recorded_control(b, seed_stats=stats)
            flat = call.inputs.numpy()
            bufs = list(flat)  # q, qd, qdd, tau [S, B, n] (views)
            outs = [a.numpy() for a in call.outputs]
            st = call.seed_stats.numpy() if stats else None
            self._captured[b] = _Captured(call, *bufs, outs, flat.reshape(-1), call.out_buffer.numpy(), st)
        return self._captured[b]

    def _run(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None, tau: np.ndarray | None):
        """Every output [S, B, ...] at the states (views of the call's buffers up to the next run)."""
        b = q.shape[1]
        if b <= MAX_CAPTURED_STATES:
            c = self._capture(b)
            c.load(q, qd, qdd, tau)
            c.call.run()
            out = c.out
        else:
            ins, ins_np, outs, outs_np = self._big(b)
            for buf, x in zip(ins_np, (q, qd, qdd, tau), strict=True):
                buf[:, :b] = 0.0 if x is None else x
            self.warp_model.control(*ins, outs)
            out = [o[:, :b] for o in outs_np]
        self._last = (q.tolist(), out)
        return out

    def _big(self, b: int):
        """Input and output buffers (Warp arrays and numpy views) for a batch of more than
        MAX_CAPTURED_STATES states, padded to the next power of two (a fleet's batch changes from tick
        to tick) and kept, so a tick allocates nothing; rows past ``b`` hold earlier states."""
        import warp as wp

        bp = 1 << (b - 1).bit_length()
        if bp not in self._bigs:
            s, n = self.n_seeds, self.n_dof
            ins = [wp.zeros((s, bp, n), dtype=wp.float64) for _ in range(4)]
            shapes = [(s, bp, n)] * 5 + [(s, bp, n, n), (s, bp), (s, bp)]
            outs = [wp.zeros(shape, dtype=wp.float64) for shape in shapes]
            self._bigs[bp] = (ins, [a.numpy() for a in ins], outs, [a.numpy() for a in outs])
        return self._bigs[bp]

    def _cached(self, q: np.ndarray) -> list[np.ndarray] | None:
        """The last evaluation's outputs if it was at exactly these positions, or at one position
        (per seed) that all of these equal."""
        if self._last is None:
            return None
        rows, out = self._last
        ql = q.tolist()
        if ql == rows:
            return out
        if all(len(r) == 1 for r in rows) and all(
            x == r[0] for qs, r in zip(ql, rows, strict=True) for x in qs
        ):
            return [np.repeat(o, q.shape[1], axis=1) for o in out]
        return None

    def _ret(self, x: np.ndarray, copy: bool = True) -> np.ndarray:
        """One seed's ``[B, ...]`` (or all seeds'), copied out of the call's buffers unless ``copy=False``."""
        x = x[0] if self.single else x
        return np.array(x) if copy else x

    def terms(self, q, qd, qdd=None, tau=None) -> dict[str, np.ndarray]:
        """Every quantity of one evaluation: ``qdd`` (forward at ``tau``), ``tau`` (inverse at
        ``qdd``), ``hqdd``, ``c``, ``g`` ``[B, n]``, ``H [B, n, n]``, ``T``, ``V [B]`` (one seed; all seeds
        ``[S, ...]``); missing ``qdd`` / ``tau`` are zero."""
        q, qd = self._states(q), self._states(qd)
        qdd = None if qdd is None else self._states(qdd)
        tau = None if tau is None else self._states(tau)
        out = self._run(q, qd, qdd, tau)
        keys = ("qdd", "hqdd", "c", "g", "tau", "H", "T", "V")
        return {k: self._ret(o) for k, o in zip(keys, out, strict=True)}

    # ---- one state (sim.protocol.inverse_at / terms_at) -----------------------------------------
    def _one(self, q: list[float], qd: list[float], qdd: list[float] | None) -> tuple[float, ...]:
        """Every output of the captured B = 1 call at one state of this seed, flattened (the order of
        ``ControlCall.out_buffer``: qdd, H qdd, c, g, tau [n] each, H [n * n], T, V)."""
        if not self.single:
            raise ValueError("a single-state evaluation needs one seed: use model.dynamics(k)")
        c = self._captured[1]
        c.load_one(q, qd, qdd, self._zeros)
        c.call.run()
        self._last = None  # the buffers the cache refers to have changed
        return c.unpack_out.unpack_from(c.out_mv)

    def seed_stats_at(self, q: list[float], qd: list[float], qdd: list[float] | None) -> tuple[float, ...]:
        """Over the seeds, the mean and the std of every output at one state (qdd None: zero), from
        the captured all-seeds B = 1 call, which reduces over the seeds in the same replay: ``2 M``
        floats, the means in the layout of one seed's read (qdd at tau = 0, H qdd, c, g, tau [n]
        each, H [n n], T, V; M = 5 n + n^2 + 2), then the stds in that layout. An ensemble's tick."""
        if self.single:
            raise ValueError("seed_stats_at evaluates every seed: use model.dynamics()")
        c = self._captured[1]
        c.load_one(q, qd, qdd, self._zeros)
        c.call.run()
        self._last = None
        return c.unpack_stats.unpack_from(c.stats_mv)

    def inverse_at(self, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
        """``tau = H qdd + c + g`` (n floats) at one state: one captured kernel call."""
        n = self.n_dof
        return list(self._one(q, qd, qdd)[4 * n : 5 * n])

    def terms_at(
        self,
        q: list[float],
        qd: list[float],
        qd_energy: list[float],
        scale: float = 1.0,
        add: list[float] | None = None,
    ) -> tuple[list[Sequence[float]], Sequence[float], float, float]:
        """``(H, b = c + g, T(q, qd_energy) = 1/2 qd_e^T H qd_e, V)`` at one state: one kernel call.
        H's rows and b are tuples (slices of the call's one read; plain loops: generator expressions
        and ``zip`` cost microseconds here); with a wrapper's torque scale and friction (``scale`` s,
        ``add`` f: :class:`ActuatedDynamics`) ``(s H, s b + f, s T, s V)`` in the same pass (lists)."""
        n = self.n_dof
        out = self._one(q, qd, None)
        k = 5 * n
        h = [out[k + i * n : k + i * n + n] for i in range(n)]
        if scale != 1.0:
            h = [[scale * x for x in row] for row in h]
        t = kinetic_energy_at(h, qd_energy)
        if add is None and scale == 1.0:
            return h, out[4 * n : k], t, out[-1]
        b = [scale * out[4 * n + i] + (0.0 if add is None else add[i]) for i in range(n)]
        return h, b, t, scale * out[-1]

    def terms_batch(
        self, q: np.ndarray, qd: np.ndarray, qd_energy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:func:`sim.protocol.batched_terms` in one evaluation: ``(H [B, n, n], b = c + g [B, n],
        T(q, qd_energy) [B], V [B])`` of this seed at B states."""
        if not self.single:
            raise ValueError("terms_batch needs one seed: use model.dynamics(k)")
        out = self._run(self._states(q), self._states(qd), None, None)
        h = np.array(out[5][0])
        t = kinetic_energy_batch(h, np.asarray(qd_energy, dtype=np.float64))  # terms_at's T, elementwise
        return h, np.array(out[4][0]), t, np.array(out[7][0])

    # ---- DynamicsModel -----------------------------------------------------------------------
    def inverse(self, q, qd, qdd) -> np.ndarray:
        """``tau = H qdd + c + g``; states sharing (q, qd) with the first share its evaluation."""
        q, qd, qdd = self._states(q), self._states(qd), self._states(qdd)
        if q.shape[1] > 1 and _same_rows(q) and _same_rows(qd):
            _, _, c, g, _, h, _, _ = self._run(q[:, :1], qd[:, :1], None, None)
            return self._ret(qdd @ h[:, 0].swapaxes(-1, -2) + (c + g), copy=False)
        return self._ret(self._run(q, qd, qdd, None)[4])

    def forward(self, q, qd, tau) -> np.ndarray:
        """``qdd = H^-1 (tau - c - g)``."""
        return self._ret(self._run(self._states(q), self._states(qd), None, self._states(tau))[0])

    def decomposition(self, q, qd, qdd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(H qdd, c, g)``, each ``[B, n]``."""
        out = self._run(self._states(q), self._states(qd), self._states(qdd), None)
        return self._ret(out[1]), self._ret(out[2]), self._ret(out[3])

    def _at_rest(self, q) -> list[np.ndarray]:
        q = self._states(q)
        out = self._cached(q)
        return out if out is not None else self._run(q, np.zeros_like(q), None, None)

    def mass_matrix(self, q) -> np.ndarray:
        return self._ret(self._at_rest(q)[5])

    def gravity(self, q) -> np.ndarray:
        return self._ret(self._at_rest(q)[3])

    def coriolis(self, q, qd) -> np.ndarray:
        return self._ret(self._run(self._states(q), self._states(qd), None, None)[2])

    def energy(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """``(T = 1/2 qd^T H qd, V)`` in J, ``[B]`` each."""
        q, qd = self._states(q), self._states(qd)
        out = self._cached(q)
        if out is None:
            out = self._run(q, qd, None, None)
        t = 0.5 * (qd[..., None, :] @ out[5] @ qd[..., :, None])[..., 0, 0]  # from H either way
        return self._ret(t, copy=False), self._ret(out[7])


# ---------------------------------------------------------------------------------------------- FF-NN


class FeedForwardDynamics:
    """Seed ``seed_index`` (or all: None) of the FF-NN baseline in float64 numpy (module docstring):
    ``inverse = inverse_net([z(q), qd, qdd])``, ``forward = forward_net([z(q), qd, tau])``; H, c, g by
    "f^-1 at structured points" in one batched call; ``energy`` raises EnergyNotAvailableError."""

    def __init__(self, model: Any, seed_index: int | None = None):
        if seed_index is not None and not -model.S <= seed_index < model.S:
            raise IndexError(f"seed index {seed_index} out of range for {model.S} seeds")
        seeds = range(model.S) if seed_index is None else [seed_index % model.S]
        self.single = seed_index is not None
        self.n_dof = model.n_dof
        self.name = model.name
        self.continuous = model.features.continuous
        self.fwd = [NumpyMLP(model.forward_net, k) for k in seeds]
        self.inv = [NumpyMLP(model.inverse_net, k) for k in seeds]

    def _eval(self, nets: list[NumpyMLP], q, qd, x) -> np.ndarray:
        q, qd, x = _f64(q), _f64(qd), _f64(x)
        if q.ndim == 3 and not self.single:  # [S, B, n]: seed s on its own states
            return np.stack([self._eval([net], *a)[0] for net, *a in zip(nets, q, qd, x, strict=True)])
        if q.ndim != 2 or q.shape[-1] != self.n_dof:
            raise ValueError(f"expected a [B, n] array with n = {self.n_dof}, got shape {q.shape}")
        inp = np.concatenate([features(q, self.continuous), qd, x], -1)
        out = [net(inp) for net in nets]
        return out[0] if self.single else np.stack(out)

    def inverse(self, q, qd, qdd) -> np.ndarray:
        return self._eval(self.inv, q, qd, qdd)

    def forward(self, q, qd, tau) -> np.ndarray:
        return self._eval(self.fwd, q, qd, tau)

    def _structured(self, q, qd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, c, g) from f^-1 at (q, 0, 0), (q, qd, 0) and (q, 0, e_i): one batched call; q [B, n]."""
        q, qd = _f64(q), _f64(qd)
        if q.ndim != 2:
            raise ValueError(f"expected a [B, n] array, got shape {q.shape}")
        b, n = q.shape
        vv, aa = np.zeros((b, n + 2, n)), np.zeros((b, n + 2, n))
        vv[:, 1] = qd
        aa[:, 2:] = np.eye(n)
        tau = self.inverse(np.repeat(q, n + 2, 0), vv.reshape(-1, n), aa.reshape(-1, n))
        tau = tau.reshape(*tau.shape[:-2], b, n + 2, n)
        g = tau[..., 0, :]
        return np.swapaxes(tau[..., 2:, :] - g[..., None, :], -1, -2), tau[..., 1, :] - g, g

    def mass_matrix(self, q) -> np.ndarray:
        return self._structured(q, np.zeros_like(_f64(q)))[0]

    def coriolis(self, q, qd) -> np.ndarray:
        return self._structured(q, qd)[1]

    def gravity(self, q) -> np.ndarray:
        return self._structured(q, np.zeros_like(_f64(q)))[2]

    def energy(self, q, qd):
        raise EnergyNotAvailableError(
            "ffnn (feed-forward baseline) has no energy model: it learns forward and inverse maps only"
        )


# ---------------------------------------------------------------------------------------------- actuated


class ActuatedDynamics:
    """An :class:`learners.models.actuation.Actuated` model as a float64 numpy DynamicsModel: the inner
    model's view (``inner.dynamics``) with, around it, the torque scale s, the friction law and the
    black-box actuator G(q) of one seed (or all): ``u = s G^-1 (tau_rb' + f'(qd))`` and
    ``qdd = inner.forward(q, qd, G u / s - f')``; H, c, g, T, V are s times the inner model's."""

    def __init__(self, model: Any, seed_index: int | None = None):
        from learners.models.actuation import (  # (actuation imports this module)
            friction_force,
            friction_force_at,
            joint_friction_terms,
        )

        self._law, self._law_at = friction_force, friction_force_at
        self.inner = model.inner.dynamics(seed_index)
        self.n_dof = model.n_dof
        self.name = model.name
        self.single = seed_index is not None
        self.s = float(model.scale())
        sel = slice(None) if seed_index is None else slice(seed_index % model.S, seed_index % model.S + 1)
        self.friction_cfg = None if model.friction is None else model.friction.cfg
        self.coefficients = {}
        if model.friction is not None:  # [S', n], the friction law's coefficients in model units
            co = model.friction.coefficients()
            self.coefficients = {k: v.detach()[sel].double().numpy()[:, None, :] for k, v in co.items()}
            if self.single:  # per joint, floats: the single-state path (_friction_at)
                self._joint_terms = [
                    joint_friction_terms({k: float(v[0, 0, j]) for k, v in self.coefficients.items()})
                    for j in range(self.n_dof)
                ]
        self.g_nets = None
        if model.g_net is not None:
            seeds = range(model.S)[sel]
            self.g_nets = [NumpyMLP(model.g_net, k) for k in seeds]
            self.continuous = model.features.continuous

    def _lead(self, x: Any) -> np.ndarray:
        """``[S', B, n]`` (S' = 1 for one seed)."""
        x = _f64(x)
        return x[None] if x.ndim == 2 else x

    def _ret(self, x: np.ndarray) -> np.ndarray:
        return x[0] if self.single else x

    def friction(self, qd) -> np.ndarray:
        """``f(qd) = s f'(qd)`` in N m (zero without friction)."""
        if self.friction_cfg is None:
            return np.zeros_like(_f64(qd))
        f = self._law(self._lead(qd), self.coefficients, self.friction_cfg.v_eps, self.friction_cfg.sign)
        return self._ret(self.s * f)

    def actuator_matrix(self, q) -> np.ndarray | None:
        """``G(q) [B, n, n]`` (None for the white-box actuator)."""
        if self.g_nets is None:
            return None
        q = self._lead(q)
        n = self.n_dof
        qs = q if q.shape[0] == len(self.g_nets) else np.broadcast_to(q, (len(self.g_nets), *q.shape[1:]))
        g = np.stack([net(features(x, self.continuous)) for net, x in zip(self.g_nets, qs, strict=True)])
        return self._ret(np.eye(n) + g.reshape(*g.shape[:-1], n, n))

    def _friction_at(self, qd: list[float]) -> list[float]:
        """``f(qd) = s f'(qd)`` (n floats) at one state, joint by joint on floats (the one law)."""
        if self.friction_cfg is None:
            return [0.0] * self.n_dof
        cfg = self.friction_cfg
        return self._law_at(qd, self._joint_terms, cfg.v_eps, cfg.sign, self.s)

    def inverse_at(self, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
        """``tau`` (n floats) at one state; the white-box actuator on floats around the inner model's
        single-state call, the black-box one through the batched path."""
        if self.g_nets is not None or not hasattr(self.inner, "inverse_at"):
            return batched_inverse_at(self, q, qd, qdd)
        s, rb, f = self.s, self.inner.inverse_at(q, qd, qdd), self._friction_at(qd)
        return [s * rb[i] + f[i] for i in range(self.n_dof)]  # (indexing: a zip here costs ~0.5 us)

    def terms_at(
        self, q: list[float], qd: list[float], qd_energy: list[float]
    ) -> tuple[list[list[float]], list[float], float, float]:
        """``(A = s H, b = s (c + g) + f(qd), s T, s V)`` at one state: the Warp inner model's one call
        (white-box actuator); with the black-box actuator or another inner model, the batched path."""
        if self.g_nets is not None or not isinstance(self.inner, WarpDynamics):
            return batched_terms_at(self, q, qd, qd_energy)
        return self.inner.terms_at(q, qd, qd_energy, self.s, self._friction_at(qd))  # s, f in its one pass

    def terms_batch(
        self, q: np.ndarray, qd: np.ndarray, qd_energy: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(s H, s (c + g) + f(qd), s T, s V)`` at B states (:func:`sim.protocol.batched_terms`) in
        one evaluation of the inner model (white-box actuator); with the black-box one by the protocol."""
        if self.g_nets is not None or not hasattr(self.inner, "terms_batch"):
            return protocol_terms(self, q, qd, qd_energy)
        h, b, t, v = self.inner.terms_batch(q, qd, qd_energy)
        s = self.s
        return s * h, s * b + self.friction(qd), s * t, s * v

    def inverse(self, q, qd, qdd) -> np.ndarray:
        rhs = self.s * _f64(self.inner.inverse(q, qd, qdd)) + self.friction(qd)
        g = self.actuator_matrix(q)
        return rhs if g is None else np.linalg.solve(g, rhs[..., None])[..., 0]

    def forward(self, q, qd, tau) -> np.ndarray:
        g = self.actuator_matrix(q)
        u = _f64(tau) if g is None else (g @ _f64(tau)[..., None])[..., 0]
        return self.inner.forward(q, qd, (u - self.friction(qd)) / self.s)

    def mass_matrix(self, q) -> np.ndarray:
        return self.s * _f64(self.inner.mass_matrix(q))

    def coriolis(self, q, qd) -> np.ndarray:
        return self.s * _f64(self.inner.coriolis(q, qd))

    def gravity(self, q) -> np.ndarray:
        return self.s * _f64(self.inner.gravity(q))

    def energy(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        t, v = self.inner.energy(q, qd)
        return self.s * _f64(t), self.s * _f64(v)
