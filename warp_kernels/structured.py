"""Thin launchers: the structured Lagrangian (DeLaN) and Hamiltonian (HNN) models on Warp arrays.

A model holds its stacked parameters as ``wp.array``s in ``spec.param_names`` order (weights
``[S, out, in]``, biases ``[S, out]``, see ``learners.reference`` for the layout) and, optionally,
gradient arrays of the same shapes that the ``*_vjp`` methods *accumulate* into. States are
``wp.array``s ``[S, B, n]`` (float32 or float64, the parameters' dtype, on the parameters' device).
Each evaluation runs one launch per layer for all S x B states; ``*_vjp`` recompute the network at
the given point and run the hand-written adjoint kernels (no ``wp.Tape``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import warp as wp

from warp_kernels import kernels as K
from warp_kernels import lane_dynamics as LD
from warp_kernels import network_kernels as NK
from warp_kernels import row_kernels as RK
from warp_kernels.buffers import (
    ControlCall,
    NetBuffers,
    RecordedCall,
    RowWorkspace,
    Workspace,
    check_array,
    one_buffer,
    seed_stats_args,
)
from warp_kernels.errors import KernelShapeError
from warp_kernels.replay import LaunchRecorder, capture_graph
from warp_kernels.spec import MLPSpec, head_size, net_names, param_shapes

KINDS = ("lagrangian", "hamiltonian")
_ACT_CODE = {"softplus": NK.ACT_SOFTPLUS, "tanh": NK.ACT_TANH}
_SCALARS = {np.dtype(np.float32): wp.float32, np.dtype(np.float64): wp.float64}


class StructuredModel:
    """Structured DeLaN (``kind="lagrangian"``) or HNN (``kind="hamiltonian"``) on Warp arrays.

    params: {name: wp.array [S, ...]} for every name of ``param_names(spec)`` (same dtype/device).
    grads: optional {name: wp.array} of the same shapes; the VJP methods accumulate into them
    (allocated as zeros when omitted; ``zero_grads()`` resets them).
    constant_weights: the caller promises never to change ``params`` (a controller's own frozen copy):
    the single-state kernels' transposed weights are then made once per workspace instead of at
    every call (~12 us per 64 x 64 layer); with the default False, in-place updates are seen.
    """

    # Depth-2 shared-trunk DeLaN with at most this many states per seed: the inverse model's
    # network and (per-state) dynamics in one launch (saves a launch, ~5 us); the forward model of
    # that network always runs fused, its dynamics on lane vectors (lane_dynamics).
    fuse_dynamics_max_states = 64
    # Depth-2 DeLaN (width a multiple of 16) with at most this many states per seed: forward and
    # inverse run one thread per state with the lane vectors over a layer's rows (row_kernels),
    # instead of 16 states per lane vector of which all but B are padding (control-loop latency).
    row_path_max_states = 2

    def __init__(
        self,
        spec: MLPSpec,
        params: Mapping[str, wp.array],
        kind: str = "lagrangian",
        grads: Mapping[str, wp.array] | None = None,
        constant_weights: bool = False,
    ) -> None:
        if kind not in KINDS:
            raise KernelShapeError(f"kind must be one of {KINDS}, got {kind!r}")
        self.spec, self.kind, self.constant_weights = spec, kind, bool(constant_weights)
        shapes = param_shapes(spec)
        missing = [k for k in shapes if k not in params]
        if missing:
            raise KernelShapeError(f"params lacks {missing}")
        first = params[next(iter(shapes))]
        if not isinstance(first, wp.array) or first.ndim != 3:
            raise KernelShapeError("params must be wp.arrays with a leading seed axis S")
        if first.dtype not in (wp.float32, wp.float64):
            raise KernelShapeError(f"params must be float32 or float64, got {first.dtype.__name__}")
        self.scalar = first.dtype
        self.n_seeds = first.shape[0]
        self.device = first.device
        for name, shape in shapes.items():
            check_array(f"params[{name!r}]", params[name], (self.n_seeds, *shape), self.scalar)
        self.params = dict(params)
        if grads is None:
            grads = {k: wp.zeros_like(v) for k, v in self.params.items()}
        for name in shapes:
            check_array(f"grads[{name!r}]", grads[name], tuple(self.params[name].shape), self.scalar)
        self.grads = dict(grads)
        self.n_dof = spec.n_dof
        self._sincos = wp.array(np.asarray(spec.sincos, dtype=np.int32), dtype=wp.int32, device=self.device)
        self._hyper = wp.array(np.array([spec.alpha, spec.eps]), dtype=self.scalar, device=self.device)
        self._act = _ACT_CODE[spec.activation]
        self._vec = K.lane_vector(self.scalar)
        ones = np.ones((1, NK.LANES), dtype=np.float32 if self.scalar == wp.float32 else np.float64)
        self._ones = wp.array(ones, dtype=self._vec, device=self.device)
        self._ws: dict[tuple[int, int], Workspace] = {}
        self._seed_models: dict[int, StructuredModel] = {}
        # Integrator steps of warp_kernels.rollout per (kind of step, B, method, h, ...): fixed
        # buffers and, on the CPU, their recorded launches or Warp graphs (so a model is not
        # thread-safe).
        self.graph_cache: dict[tuple[Any, ...], Any] = {}
        self._recorder = LaunchRecorder()  # every launch goes through it: recordable for direct replay

    # ------------------------------------------------------------------ plumbing
    def _k(self, name: str) -> wp.Kernel:
        for table in (RK.OVERLOADS, LD.OVERLOADS):
            if name in table[self.scalar]:
                return table[self.scalar][name]
        return K.kernel_for(name, self.scalar)

    def _launch(self, name: str, dim: Sequence[int], args: list[Any]) -> None:
        self._recorder.launch(self._k(name), tuple(dim), args, self.device)

    def _zero(self, *arrays: wp.array) -> None:
        self._recorder.forbid("zero_()")
        for x in arrays:
            x.zero_()

    def recorded(self, what: str, n_states: int = 1) -> RecordedCall:
        """Capture ``forward`` or ``inverse`` on fixed buffers for low-latency repeated calls.

        Returns a RecordedCall: write the inputs into ``.x, .v, .a`` ([S, n_states, n]; a is tau
        for "forward", qdd / pdot for "inverse"), call ``.run()``, read ``.out`` (qdd, pdot or tau).
        The launches are captured once into a Warp graph (on the CPU, Warp's API capture) and
        replayed without Python argument packing, which costs ~0.3 us per kernel argument per
        launch otherwise. The weights are read at each run (in-place updates are seen)."""
        if what not in ("forward", "inverse"):
            raise KernelShapeError(f"what must be 'forward' or 'inverse', got {what!r}")
        shape = (self.n_seeds, n_states, self.n_dof)
        x, v, a, out, other = (wp.zeros(shape, dtype=self.scalar, device=self.device) for _ in range(5))

        def call() -> None:
            if what == "inverse":
                self.inverse(x, v, a, out)
            else:
                self.deriv(x, v, a, other, out, keep=False)

        call()  # allocates the workspaces outside the capture
        return RecordedCall(x, v, a, out, other, capture_graph(self.device, call))

    def recorded_control(
        self, n_states: int = 1, seed: int | None = None, seed_stats: bool = False
    ) -> ControlCall:
        """Capture ``control`` on fixed buffers: everything a controller needs per tick in one replay.
        ``seed``: that seed alone (buffers ``[1, n_states, ...]``, on ``seed_model(seed)``), or every
        seed (None, ``[S, n_states, ...]``); ``seed_stats`` (every seed, S >= 2): the replay also
        reduces the outputs over the seeds (``ControlCall.seed_stats``). Write ``q, qd, qdd, tau``,
        ``.run()``, read the outputs (see ControlCall). The weights are read at each run."""
        model = self if seed is None else self.seed_model(seed)
        s, b, n = model.n_seeds, int(n_states), self.n_dof
        if seed_stats and (seed is not None or s < 2):
            raise KernelShapeError("seed_stats reduces over every seed of a stack of at least 2 seeds")
        inputs = wp.zeros((4, s, b, n), dtype=self.scalar, device=self.device)
        ins = [inputs[k] for k in range(4)]
        shapes = [(s, b, n)] * 5 + [(s, b, n, n), (s, b), (s, b)]
        buffer, outs = one_buffer(shapes, self.scalar, self.device)  # one read gets every output
        stats = seed_stats_args(shapes, buffer) if seed_stats else None

        def call() -> None:
            model.control(*ins, outs)
            if stats is not None:
                self._launch("seed_mean_std_kernel", (stats[1].shape[0],), stats)

        call()  # allocates the workspaces outside the capture
        if self.device.is_cpu:  # the kernel's own entry point (replay.DirectReplay): ~2 us less than a graph
            replay = model._recorder.record(call).run
        else:
            replay = functools.partial(wp.capture_launch, capture_graph(self.device, call))
        return ControlCall(*ins, *outs, replay, inputs, buffer, None if stats is None else stats[-1])

    def seed_model(self, seed: int) -> StructuredModel:
        """Seed ``seed`` alone as a one-seed StructuredModel on views of this model's weights and
        gradients (no copy: in-place updates are seen); cached."""
        if not -self.n_seeds <= seed < self.n_seeds:
            raise KernelShapeError(f"seed {seed} out of range for {self.n_seeds} seeds")
        seed %= self.n_seeds
        if seed not in self._seed_models:
            one = {k: v[seed : seed + 1] for k, v in self.params.items()}
            grads = {k: v[seed : seed + 1] for k, v in self.grads.items()}
            self._seed_models[seed] = StructuredModel(self.spec, one, self.kind, grads, self.constant_weights)
        return self._seed_models[seed]

    def zero_grads(self) -> None:
        self._zero(*self.grads.values())

    def workspace(self, n_states: int, slot: int = 0) -> Workspace:
        """The (cached) scratch arrays for B = n_states; ``slot`` selects one of several sets (the
        rollout keeps one per RK4 stage so the adjoint can reuse the stage's network pass)."""
        if (n_states, slot) not in self._ws:
            s, b, n, sp = self.n_seeds, n_states, self.n_dof, self.spec
            nb = (b + NK.LANES - 1) // NK.LANES

            def z(*shape: int) -> wp.array:
                return wp.zeros(shape, dtype=self.scalar, device=self.device)

            def zb(*shape: int) -> wp.array:
                return wp.zeros(shape, dtype=self._vec, device=self.device)

            nets = {}
            for net in net_names(sp):
                rows = [sp.width] * sp.depth + [head_size(sp, net)]
                layers = [[zb(s, nb, r) if i % 2 == 0 else zb(s, nb, n, r) for r in rows] for i in range(6)]
                hs = head_size(sp, net)
                cache = 2 * n if net != "vnet" else 0  # L_ii and sigmoid rows (see kernels.py)
                nets[net] = NetBuffers(
                    *layers, z(s, b, hs + cache), z(s, b, n, hs), z(s, b, hs), z(s, b, n, hs)
                )
            self._ws[(n_states, slot)] = Workspace(
                n_blocks=nb,
                x=zb(s, nb, sp.n_in),
                jx=zb(s, nb, n, sp.n_in),
                adj_x=zb(s, nb, sp.n_in),
                adj_jx=zb(s, nb, n, sp.n_in),
                nets=nets,
                ld=z(s, b, n, n),
                ch=z(s, b, n, n),
                vec=z(s, b, K.VEC_WS_ROWS, n),
                zeros=z(s, b, n),
                adj_q=z(s, b, n),
                adj_v=z(s, b, n),
                adj_tau=z(s, b, n),
                ld_blk=zb(s, nb, n, n),
                ch_blk=zb(s, nb, n, n),
                dyn_blk=zb(s, nb, LD.DYN_WS_ROWS, n),
            )
        return self._ws[(n_states, slot)]

    def reserve(self, n_states: int, slots: int = 1) -> None:
        """Allocate now the workspaces that ``deriv`` / ``deriv_vjp`` use for B = n_states in slots
        0 .. slots - 1 (e.g. before a graph capture, which must not allocate)."""
        for slot in range(slots):
            self.workspace(n_states, slot)
        if self._row_path(n_states) or self._row_control(n_states):
            self._row_workspace(n_states)

    def check_state(self, name: str, arr: Any, n_states: int | None = None) -> int:
        """Validate a state array [S, B, n]; returns B."""
        if not isinstance(arr, wp.array) or arr.ndim != 3:
            raise KernelShapeError(f"{name} must be a wp.array [S, B, n], got {getattr(arr, 'shape', arr)}")
        b = arr.shape[1] if n_states is None else n_states
        check_array(name, arr, (self.n_seeds, b, self.n_dof), self.scalar)
        if arr.device != self.device:
            raise KernelShapeError(f"{name} is on {arr.device}, the model on {self.device}")
        return b

    def _heads(self, ws: Workspace) -> tuple[wp.array, wp.array, wp.array, wp.array, int]:
        """(lz, ljz, vz, vjz, v_row) views of the head outputs in the workspace."""
        if self.spec.shared_trunk:
            t = ws.nets["trunk"]
            return t.head, t.jhead, t.head, t.jhead, self.spec.n_chol
        ln, vn = ws.nets["lnet"], ws.nets["vnet"]
        return ln.head, ln.jhead, vn.head, vn.jhead, 0

    def _adj_heads(self, ws: Workspace) -> tuple[wp.array, wp.array, wp.array]:
        """(adj_lz, adj_ljz, adj_vjz) for the head outputs."""
        if self.spec.shared_trunk:
            t = ws.nets["trunk"]
            return t.adj_head, t.adj_jhead, t.adj_jhead
        return ws.nets["lnet"].adj_head, ws.nets["lnet"].adj_jhead, ws.nets["vnet"].adj_jhead

    def _layer_io(self, net: str, ws: Workspace, k: int) -> tuple[wp.array, wp.array, int]:
        """(input h, input jh, this layer's activation) of layer k (k = depth is the head)."""
        act = NK.ACT_IDENTITY if k == self.spec.depth else self._act
        if k == 0:
            return ws.x, ws.jx, act
        buf = ws.nets[net]
        return buf.h[k - 1], buf.jh[k - 1], act

    def _layer_params(self, net: str, k: int) -> tuple[str, str]:
        tag = "h" if k == self.spec.depth else str(k)
        return f"{net}_w{tag}", f"{net}_b{tag}"

    def eval_network(self, q: wp.array, slot: int = 0, keep: bool = True) -> Workspace:
        """Run features and every layer at q [S, B, n]; the head outputs land in the workspace.

        Depth 2 (the default) runs one fused launch per network (``mlp2_blk_fwd_kernel``), other
        depths one launch per layer; both leave the same buffers for the adjoint. keep=False (a
        pass no adjoint will reuse; CPU): the fused launch keeps only the head outputs, running
        every lane block through one cache-resident block of the layer buffers."""
        b = self.check_state("q", q)
        ws = self.workspace(b, slot)
        s, nb = self.n_seeds, ws.n_blocks
        if self.spec.depth == 2:  # one fused launch per network
            for net in net_names(self.spec):
                self._launch("mlp2_blk_fwd_kernel", (s, nb), self._mlp2_args(net, q, ws, keep))
            return ws
        self._launch("features_blk_fwd_kernel", (s, nb), [q, self._sincos, self._ones, ws.x, ws.jx])
        for net in net_names(self.spec):
            buf = ws.nets[net]
            for k in range(self.spec.depth + 1):
                h, jh, act = self._layer_io(net, ws, k)
                wname, bname = self._layer_params(net, k)
                args = [self.params[wname], self.params[bname], self._ones, h, jh, act]
                args += [buf.z[k], buf.jz[k], buf.h[k], buf.jh[k]]
                groups = (self.params[wname].shape[1] + NK.FWD_ROWS - 1) // NK.FWD_ROWS
                self._launch("dense_blk_fwd_kernel", (s, nb, groups), args)
            n_diag = 0 if net == "vnet" else self.n_dof
            args = [buf.h[-1], buf.jh[-1], self._hyper, n_diag, buf.head, buf.jhead]
            self._launch("unpack_blk_kernel", (s, b), args)
        return ws

    def _fused(self, n_states: int) -> bool:
        """Whether the inverse model's network and dynamics run as one launch (fuse_dynamics_max_states)."""
        sp = self.spec
        return n_states <= self.fuse_dynamics_max_states and sp.depth == 2 and sp.shared_trunk

    def _row_path(self, n_states: int) -> bool:
        """Whether a Lagrangian forward / inverse runs on the single-state kernels (row_path_max_states)."""
        small = n_states <= self.row_path_max_states
        return self.kind == "lagrangian" and small and self._row_shape()

    def _row_shape(self) -> bool:
        """Whether the networks fit the single-state kernels (depth 2, width a multiple of LANES and
        at least the feature count)."""
        sp = self.spec
        return sp.depth == 2 and sp.width % NK.LANES == 0 and sp.n_in <= sp.width

    def _row_control(self, n_states: int) -> bool:
        """Whether ``control`` runs on the single-state kernels: at any batch, where the shape allows (they
        beat the lane-block pass at every batch measured; float64 Furuta, us a state, row / blocks: 17 /
        58 at B = 9, 5.7 / 19.1 at B = 512)."""
        return self._row_shape()

    def _row_workspace(self, n_states: int) -> RowWorkspace:
        key = (n_states, "row")
        if key not in self._ws:
            s, b, n, sp = self.n_seeds, n_states, self.n_dof, self.spec

            def z(*shape: int) -> wp.array:
                return wp.zeros(shape, dtype=self.scalar, device=self.device)

            def zb(*shape: int) -> wp.array:
                return wp.zeros(shape, dtype=self._vec, device=self.device)

            g = sp.width // NK.LANES
            scratch = [z(s, b, 1 + n, sp.n_in), zb(s, b, 1 + n, g), zb(s, b, 1 + n, g)]  # value + n tangents
            views, heads = {}, {}
            for net in net_names(sp):  # transposed hidden weights (filled per call), lane views
                p = self.params
                wt = [z(s, sp.n_in, sp.width), z(s, sp.width, sp.width)]
                seen = (wt[0], p[f"{net}_b0"], wt[1], p[f"{net}_b1"], p[f"{net}_wh"])
                views[net] = (*wt, *(self._lane_view(x) for x in seen))
                hs, cache = head_size(sp, net), (2 * n if net != "vnet" else 0)
                heads[net] = (z(s, b, hs + cache), z(s, b, n, hs))
            outs = [z(s, b, n) for _ in range(5)] + [z(s, b, n, n), z(s, b), z(s, b)]
            self._ws[key] = RowWorkspace(  # type: ignore[assignment]
                views, scratch, heads, z(s, b, n, n), z(s, b, n, n),
                z(s, b, K.VEC_WS_ROWS, n), z(s, b, n), outs,
            )  # fmt: skip
        return self._ws[key]  # type: ignore[return-value]

    def _lane_view(self, w: wp.array) -> wp.array:
        """A contiguous [S, ..., in] parameter (a weight [S, out, in] or a bias [S, out]) seen as
        [S, ..., in / LANES] lane vectors (no copy; the view holds ``w``, so a recorded launch on it
        outlives this model safely)."""
        *lead, cols = w.shape
        strides = (*w.strides[:-1], NK.LANES * w.strides[-1])
        shape = (*lead, cols // NK.LANES)
        view = wp.array(ptr=w.ptr, dtype=self._vec, shape=shape, strides=strides, device=self.device)
        view.keep_alive = w
        return view

    def _row_control_launch(
        self, q: wp.array, qd: wp.array, qdd: wp.array, tau: wp.array, outs: Sequence[wp.array]
    ) -> None:
        """Launch row_control_kernel for B = q.shape[1] states (outputs as in ``control``), after
        row_weights_kernel has transposed each network's hidden weights (read at every call)."""
        b = q.shape[1]
        rw, p, nets = self._row_workspace(b), self.params, net_names(self.spec)
        weights = {}
        for net in nets:
            w0t, w1t, *lanes = rw.views[net]  # lanes: w0^T, b0, w1^T, b1, wh as lane vectors
            if not (self.constant_weights and rw.transposed):
                args = [p[f"{net}_w0"], p[f"{net}_w1"], w0t, w1t]
                self._launch("row_weights_kernel", (self.n_seeds, self.spec.width), args)
            weights[net] = [*lanes, p[f"{net}_bh"]]
        rw.transposed = True
        lnet, vnet = nets[0], nets[-1]
        v_row = self.spec.n_chol if self.spec.shared_trunk else 0
        kind = int(self.kind == "hamiltonian")
        args = [kind, len(nets) - 1, self._sincos, self._hyper, self._act]
        args += [*weights[lnet], *weights[vnet], v_row, q, qd, qdd, tau, *rw.scratch]
        args += [*rw.heads[lnet], *rw.heads[vnet], rw.ld, rw.ch, rw.vec, *outs]
        self._launch("row_control_kernel", (self.n_seeds, b), args)

    def _tmp(self, ws: Workspace) -> list[wp.array]:
        """Three [S, B, n] scratch outputs of the workspace (the unused parts of the inverse)."""
        while len(ws.tmp) < 3:
            ws.tmp.append(wp.zeros_like(ws.zeros))
        return ws.tmp[:3]

    def _mlp2_args(self, net: str, q: wp.array, ws: Workspace, keep: bool) -> list[Any]:
        """Arguments of mlp2_blk_fwd_kernel (the leading ones of the fused network + dynamics kernels)."""
        buf = ws.nets[net]
        n_diag = 0 if net == "vnet" else self.n_dof
        keep_blocks = int(keep or not self.device.is_cpu)
        args = [q, self._sincos, self._ones, self._hyper, n_diag, self._act, keep_blocks]
        args += [self.params[f"{net}_{p}"] for p in ("w0", "b0", "w1", "b1", "wh", "bh")]
        args += [ws.x, ws.jx]
        for k in range(3):
            args += [buf.z[k], buf.jz[k], buf.h[k], buf.jh[k]]
        return [*args, buf.head, buf.jhead]

    def _zero_adjoints(self, ws: Workspace) -> None:
        """Zero the accumulated adjoints (features: both networks add; heads: the dynamics
        adjoints add); the hidden-layer adjoints are overwritten by dense_act_blk_bwd_input_kernel."""
        self._zero(ws.adj_x, ws.adj_jx)
        for buf in ws.nets.values():
            self._zero(buf.adj_head, buf.adj_jhead)

    def _network_vjp(self, q: wp.array, ws: Workspace, adj_q: wp.array) -> None:
        """Back-propagate the head adjoints in ws through the layers; adj_q += d/dq, grads += d/dW."""
        s, nb = self.n_seeds, ws.n_blocks
        for net in net_names(self.spec):
            buf = ws.nets[net]
            rows = buf.adj_head.shape[2]
            args = [buf.adj_head, buf.adj_jhead, self._ones, buf.adj_z[-1], buf.adj_jz[-1]]
            self._launch("pack_blk_kernel", (s, nb, rows), args)  # identity head: adj_z = adj_h
            for k in range(self.spec.depth, -1, -1):
                h, jh, _ = self._layer_io(net, ws, k)
                wname, bname = self._layer_params(net, k)
                w = self.params[wname]
                rows, n_in = w.shape[1], w.shape[2]
                adj_z, adj_jz = buf.adj_z[k], buf.adj_jz[k]
                grads = [self.grads[wname], self.grads[bname]]
                if n_in % NK.STRIP_INPUTS == 0:  # + one input group for the bias
                    per_block = n_in * (1 + self.n_dof) * wp.types.type_size_in_bytes(self._vec)
                    c, r = min(max(NK.STRIP_CACHE_BYTES // per_block, 4), 64), NK.STRIP_ROWS
                    args = [h, jh, self._ones, adj_z, adj_jz, c, *grads]
                    dim = (s, -(-nb // c), -(-rows // r), n_in // NK.STRIP_INPUTS + 1)
                    self._launch("dense_blk_bwd_weights_strip_kernel", dim, args)
                else:
                    c, g = NK.WGRAD_CHUNK, NK.ROWS_PER_THREAD
                    args = [h, jh, self._ones, adj_z, adj_jz, c, *grads]
                    dim = (s, -(-nb // c), -(-rows // g), -(-n_in // g) + 1)  # + the bias group
                    self._launch("dense_blk_bwd_weights_kernel", dim, args)
                if k > 0:  # through the previous layer's activation: its adj_z, adj_jz (overwritten)
                    args = [w, buf.z[k - 1], buf.jz[k - 1], self._act, adj_z, adj_jz]
                    args += [buf.adj_z[k - 1], buf.adj_jz[k - 1]]
                    if self.n_dof == 2:  # values and both tangents in one pass, 4 inputs per thread
                        self._launch("dense_act_blk_bwd_input_n2_kernel", (s, nb, -(-n_in // 4)), args)
                    else:
                        groups = -(-n_in // NK.STRIP_INPUTS)
                        self._launch("dense_act_blk_bwd_input_kernel", (s, nb, groups), args)
                else:  # features: both networks add into adj_x, adj_jx (zeroed by _zero_adjoints)
                    args = [w, adj_z, adj_jz, 1, ws.adj_x, ws.adj_jx]
                    groups = -(-n_in // NK.ROWS_PER_THREAD)
                    self._launch("dense_blk_bwd_input_kernel", (s, nb, groups), args)
        self._launch("features_blk_bwd_kernel", (s, nb), [q, self._sincos, ws.adj_x, ws.adj_jx, adj_q])

    def _out(self, arr: wp.array | None, *shape: int) -> wp.array:
        if arr is None:
            return wp.zeros(shape, dtype=self.scalar, device=self.device)
        check_array("out", arr, shape, self.scalar)
        return arr

    # ------------------------------------------------------------------ quantities
    def matrix_and_energy(self, q: wp.array, v: wp.array) -> tuple[wp.array, wp.array, wp.array]:
        """(M = L L^T + eps I [S,B,n,n], T = 1/2 v^T M v [S,B], V [S,B]).

        M is H (Lagrangian, v = qd) or H^-1 (Hamiltonian, v = p)."""
        b = self.check_state("q", q)
        self.check_state("v", v, b)
        ws = self.eval_network(q, keep=False)
        lz, _, vz, _, v_row = self._heads(ws)
        s, n = self.n_seeds, self.n_dof
        m = wp.zeros((s, b, n, n), dtype=self.scalar, device=self.device)
        t = wp.zeros((s, b), dtype=self.scalar, device=self.device)
        pot = wp.zeros((s, b), dtype=self.scalar, device=self.device)
        self._launch("pd_matrix_energy_kernel", (s, b), [lz, vz, v_row, self._hyper, v, m, t, pot])
        return m, t, pot

    def energy(self, q: wp.array, v: wp.array) -> tuple[wp.array, wp.array]:
        """(kinetic T [S, B], potential V [S, B]) in J; v is qd (Lagrangian) or p (Hamiltonian)."""
        _, t, pot = self.matrix_and_energy(q, v)
        return t, pot

    def energy_vjp(
        self,
        q: wp.array,
        v: wp.array,
        adj_t: wp.array,
        adj_pot: wp.array,
        adj_q: wp.array,
        adj_v: wp.array,
    ) -> None:
        """Accumulate the VJP of ``energy(q, v)`` for (adj_t, adj_pot) [S, B] into adj_q, adj_v
        [S, B, n] and the parameter grads."""
        b = self.check_state("q", q)
        for name, arr in (("v", v), ("adj_q", adj_q), ("adj_v", adj_v)):
            self.check_state(name, arr, b)
        check_array("adj_t", adj_t, (self.n_seeds, b), self.scalar)
        check_array("adj_pot", adj_pot, (self.n_seeds, b), self.scalar)
        ws = self.eval_network(q)
        self._zero_adjoints(ws)
        lz, _, _, _, v_row = self._heads(ws)
        adj_lz = self._adj_heads(ws)[0]
        adj_vz = ws.nets["trunk" if self.spec.shared_trunk else "vnet"].adj_head
        args = [lz, v_row, self._hyper, v, adj_t, adj_pot, ws.vec, adj_lz, adj_vz, adj_v]
        self._launch("pd_energy_bwd_kernel", (self.n_seeds, b), args)
        self._network_vjp(q, ws, adj_q)

    def mass_matrix(self, q: wp.array) -> wp.array:
        """H(q) [S, B, n, n] (for the Hamiltonian model the inverse of its predicted H^-1)."""
        m, _, _ = self.matrix_and_energy(q, q)
        if self.kind == "lagrangian":
            return m
        return wp.array(np.linalg.inv(m.numpy()), dtype=self.scalar, device=self.device)

    def decomposition(
        self, q: wp.array, qd: wp.array, qdd: wp.array
    ) -> tuple[wp.array, wp.array, wp.array, wp.array]:
        """(H qdd, c, g, tau = their sum), each [S, B, n]: the Lagrangian form of either model (for the
        Hamiltonian, H is the inverse of the predicted H^-1, applied by Cholesky solves)."""
        b = self.check_state("q", q)
        self.check_state("qd", qd, b)
        self.check_state("qdd", qdd, b)
        ws = self.eval_network(q, keep=False)
        lz, ljz, _, vjz, v_row = self._heads(ws)
        outs = [self._out(None, self.n_seeds, b, self.n_dof) for _ in range(4)]
        if self.kind == "lagrangian":
            args = [lz, ljz, vjz, v_row, self._hyper, qd, qdd, ws.ld, ws.vec, *outs]
        else:
            args = [lz, ljz, vjz, v_row, self._hyper, qd, qdd, ws.ld, ws.ch, ws.vec, *outs]
        self._launch(f"{self.kind[:3]}_decomposition_kernel", (self.n_seeds, b), args)
        return outs[0], outs[1], outs[2], outs[3]

    def inverse(self, q: wp.array, v: wp.array, a: wp.array, tau_out: wp.array | None = None) -> wp.array:
        """Inverse model tau [S, B, n]: (q, qd, qdd) for the Lagrangian, (q, p, pdot) Hamiltonian."""
        b = self.check_state("q", q)
        self.check_state("v", v, b)
        self.check_state("a", a, b)
        tau_out = self._out(tau_out, self.n_seeds, b, self.n_dof)
        s = self.n_seeds
        if self._row_path(b):
            outs = self._row_workspace(b).outs
            self._row_control_launch(q, v, a, self._row_workspace(b).zeros, [*outs[:4], tau_out, *outs[5:]])
            return tau_out
        if self.kind == "lagrangian" and self._fused(b):
            ws = self.workspace(b)
            args = self._mlp2_args("trunk", q, ws, False)
            args += [self.spec.n_chol, v, a, ws.ld, ws.vec, *self._tmp(ws), tau_out]
            self._launch("mlp2_lag_decomposition_kernel", (s, ws.n_blocks), args)
            return tau_out
        ws = self.eval_network(q, keep=False)
        lz, ljz, _, vjz, v_row = self._heads(ws)
        if self.kind == "lagrangian":
            args = [lz, ljz, vjz, v_row, self._hyper, v, a, ws.ld, ws.vec, *self._tmp(ws), tau_out]
            self._launch("lag_decomposition_kernel", (s, b), args)
        else:  # tau = pdot - pdot_free(tau = 0)
            qdot = self._out(None, s, b, self.n_dof)
            pfree = self._out(None, s, b, self.n_dof)
            args = [lz, ljz, vjz, v_row, self._hyper, v, ws.zeros, ws.vec, qdot, pfree]
            self._launch("ham_forward_kernel", (s, b), args)
            self._launch("axpy_kernel", K.elementwise_dim(s, b), [a, pfree, -1.0, tau_out])
        return tau_out

    def inverse_forward(
        self, q: wp.array, qd: wp.array, qdd: wp.array, tau: wp.array, tau_out: wp.array, qdd_out: wp.array
    ) -> None:
        """DeLaN's combined loss pair from one network pass (workspace slot 0, kept for
        ``inverse_forward_vjp(reuse=True)``): tau_out = f^-1(q, qd, qdd) and qdd_out = f(q, qd, tau),
        all [S, B, n]."""
        if self.kind != "lagrangian":
            raise KernelShapeError("inverse_forward is the Lagrangian model's (use deriv / inverse)")
        b = self.check_state("q", q)
        for name, arr in (("qd", qd), ("qdd", qdd), ("tau", tau), ("tau_out", tau_out), ("qdd_out", qdd_out)):
            self.check_state(name, arr, b)
        ws, s = self.eval_network(q), self.n_seeds
        lz, ljz, _, vjz, v_row = self._heads(ws)
        args = [lz, ljz, vjz, v_row, self._hyper, qd, qdd, ws.ld, ws.vec, *self._tmp(ws), tau_out]
        self._launch("lag_decomposition_kernel", (s, b), args)
        args = [lz, ljz, vjz, v_row, self._hyper, qd, tau, ws.ld, ws.ch, ws.vec, qdd_out]
        self._launch("lag_forward_kernel", (s, b), args)

    def inverse_forward_vjp(
        self,
        q: wp.array,
        qd: wp.array,
        qdd: wp.array,
        qdd_hat: wp.array,
        adj_tau_hat: wp.array,
        adj_qdd_hat: wp.array,
        adj_q: wp.array,
        adj_qd: wp.array,
        adj_qdd: wp.array,
        adj_tau: wp.array,
        reuse: bool = False,
    ) -> None:
        """Accumulate the VJP of ``inverse_forward`` (qdd_hat its forward output) for the adjoints
        of (tau_hat, qdd_hat) into adj_q, adj_qd, adj_qdd, adj_tau [S, B, n] and the grads; one
        network adjoint for both. reuse=True takes the network pass the last ``inverse_forward``
        at this q left in workspace slot 0 (the caller guarantees it)."""
        b = self.check_state("q", q)
        for name, arr in (("qd", qd), ("qdd", qdd), ("qdd_hat", qdd_hat), ("adj_tau_hat", adj_tau_hat)):
            self.check_state(name, arr, b)
        for name, arr in (("adj_qdd_hat", adj_qdd_hat), ("adj_q", adj_q), ("adj_qd", adj_qd)):
            self.check_state(name, arr, b)
        self.check_state("adj_qdd", adj_qdd, b)
        self.check_state("adj_tau", adj_tau, b)
        ws, s = (self.workspace(b) if reuse else self.eval_network(q)), self.n_seeds
        self._zero_adjoints(ws)
        lz, ljz, _, _, v_row = self._heads(ws)
        adj_heads = self._adj_heads(ws)
        args = [lz, ljz, v_row, self._hyper, qd, qdd, adj_tau_hat, ws.ld, ws.vec, *adj_heads, adj_qd, adj_qdd]
        self._launch("lag_inverse_bwd_kernel", (s, b), args)
        args = [lz, ljz, v_row, self._hyper, qd, qdd_hat, adj_qdd_hat, ws.ld, ws.ch, ws.vec, *adj_heads]
        self._launch("lag_forward_bwd_kernel", (s, b), [*args, adj_qd, adj_tau])
        self._network_vjp(q, ws, adj_q)

    def deriv(
        self,
        x: wp.array,
        v: wp.array,
        tau: wp.array,
        dx_out: wp.array,
        dv_out: wp.array,
        slot: int = 0,
        keep: bool = True,
    ) -> None:
        """State derivative: (qd, qdd) for the Lagrangian, (qdot, pdot) for the Hamiltonian.

        The network pass stays in workspace ``slot`` for a following ``deriv_vjp(reuse=True)``
        (unless keep=False: see ``eval_network``)."""
        b = self.check_state("x", x)
        self.check_state("v", v, b)
        self.check_state("tau", tau, b)
        s = self.n_seeds
        if self._row_path(b) and not keep:
            self._launch("copy_kernel", K.elementwise_dim(s, b), [v, dx_out])  # one state per thread
            rw = self._row_workspace(b)
            self._row_control_launch(x, v, rw.zeros, tau, [dv_out, *rw.outs[1:]])
            return
        if self.kind == "lagrangian" and self.spec.depth == 2 and self.spec.shared_trunk:
            self._launch("copy_kernel", K.elementwise_dim(s, b), [v, dx_out])  # then one launch per block
            ws = self.workspace(b, slot)
            args = self._mlp2_args("trunk", x, ws, keep)
            args += [self.spec.n_chol, v, tau, ws.ld_blk, ws.ch_blk, ws.dyn_blk, dv_out]
            self._launch("mlp2_lag_forward_blk_kernel", (s, ws.n_blocks), args)
            return
        ws = self.eval_network(x, slot, keep)
        lz, ljz, _, vjz, v_row = self._heads(ws)
        if self.kind == "lagrangian":
            self._launch("copy_kernel", K.elementwise_dim(s, b), [v, dx_out])
            args = [lz, ljz, vjz, v_row, self._hyper, v, tau, ws.ld, ws.ch, ws.vec, dv_out]
            self._launch("lag_forward_kernel", (s, b), args)
        else:
            args = [lz, ljz, vjz, v_row, self._hyper, v, tau, ws.vec, dx_out, dv_out]
            self._launch("ham_forward_kernel", (s, b), args)

    def forward(self, x: wp.array, v: wp.array, tau: wp.array) -> wp.array | tuple[wp.array, wp.array]:
        """Lagrangian: qdd [S, B, n]. Hamiltonian: (qdot, pdot)."""
        b = self.check_state("x", x)
        dx = self._out(None, self.n_seeds, b, self.n_dof)
        dv = self._out(None, self.n_seeds, b, self.n_dof)
        self.deriv(x, v, tau, dx, dv, keep=False)
        return dv if self.kind == "lagrangian" else (dx, dv)

    def control(
        self, q: wp.array, qd: wp.array, qdd: wp.array, tau: wp.array, outs: Sequence[wp.array]
    ) -> None:
        """Every controller quantity from one network pass per state, in (q, qd) coordinates for both
        kinds (the Hamiltonian's H is the inverse of its predicted H^-1).

        Inputs [S, B, n]: q, qd, qdd (for the inverse model), tau (for the forward model). ``outs``:
        qdd = H^-1 (tau - c - g), H qdd, c, g, tau = H qdd + c + g (each [S, B, n]), H [S, B, n, n],
        T = 1/2 qd^T H qd and V [S, B] (J). One launch per state on the single-state kernels
        (depth 2, width a multiple of 16: _row_control), else the network pass in
        lane blocks and one per-state launch."""
        b = self.check_state("q", q)
        for name, arr in (("qd", qd), ("qdd", qdd), ("tau", tau)):
            self.check_state(name, arr, b)
        s, n = self.n_seeds, self.n_dof
        if len(outs) != 8:
            raise KernelShapeError(f"control needs 8 outputs, got {len(outs)}")
        for i, out in enumerate(outs):
            check_array(f"outs[{i}]", out, ((s, b, n), (s, b, n, n), (s, b))[(i > 4) + (i > 5)], self.scalar)
        if self._row_control(b):
            self._row_control_launch(q, qd, qdd, tau, outs)
            return
        ws = self.eval_network(q, keep=False)
        lz, ljz, vz, vjz, v_row = self._heads(ws)
        args = [int(self.kind == "hamiltonian"), lz, ljz, vz, vjz, v_row, self._hyper, qd, qdd, tau]
        self._launch("control_kernel", (s, b), [*args, ws.ld, ws.ch, ws.vec, *outs])

    # ------------------------------------------------------------------ adjoints
    def deriv_vjp(
        self,
        x: wp.array,
        v: wp.array,
        tau: wp.array,
        dv: wp.array | None,
        adj_dx: wp.array | None,
        adj_dv: wp.array | None,
        adj_x: wp.array,
        adj_v: wp.array,
        adj_tau: wp.array,
        slot: int = 0,
        reuse: bool = False,
    ) -> None:
        """Accumulate the VJP of ``deriv`` into adj_x, adj_v, adj_tau and the parameter grads.

        dv is the Lagrangian qdd = deriv(x, v, tau)[1] (needed by its adjoint; None recomputes it).
        adj_dx / adj_dv may be None (zero). reuse=True skips the network pass, taking the one the
        last ``deriv(x, ..., slot=slot)`` left in that workspace (the caller guarantees it is x)."""
        b = self.check_state("x", x)
        s = self.n_seeds
        if self.kind == "lagrangian":
            if adj_dx is not None:
                self._launch("accumulate_kernel", K.elementwise_dim(s, b), [adj_dx, 1.0, adj_v])
            if adj_dv is None:
                return
            if dv is None:
                dv = self.forward(x, v, tau)
                reuse = False
            ws = self.workspace(x.shape[1], slot) if reuse else self.eval_network(x, slot)
            self._zero_adjoints(ws)
            lz, ljz, _, _, v_row = self._heads(ws)
            adj_lz, adj_ljz, adj_vjz = self._adj_heads(ws)
            args = [lz, ljz, v_row, self._hyper, v, dv, adj_dv, ws.ld, ws.ch, ws.vec]
            args += [adj_lz, adj_ljz, adj_vjz, adj_v, adj_tau]
            self._launch("lag_forward_bwd_kernel", (s, b), args)
        else:
            ws = self.workspace(x.shape[1], slot) if reuse else self.eval_network(x, slot)
            self._zero_adjoints(ws)
            lz, ljz, _, _, v_row = self._heads(ws)
            adj_lz, adj_ljz, adj_vjz = self._adj_heads(ws)
            a_dx = ws.zeros if adj_dx is None else adj_dx
            a_dv = ws.zeros if adj_dv is None else adj_dv
            args = [
                lz,
                ljz,
                v_row,
                self._hyper,
                v,
                a_dx,
                a_dv,
                ws.vec,
                adj_lz,
                adj_ljz,
                adj_vjz,
                adj_v,
                adj_tau,
            ]
            self._launch("ham_forward_bwd_kernel", (s, b), args)
        self._network_vjp(x, ws, adj_x)

    def inverse_vjp(
        self,
        q: wp.array,
        v: wp.array,
        a: wp.array,
        adj_tau: wp.array,
        adj_q: wp.array,
        adj_v: wp.array,
        adj_a: wp.array,
    ) -> None:
        """Accumulate the VJP of ``inverse(q, v, a)`` for adj_tau into adj_q, adj_v, adj_a, grads."""
        b = self.check_state("q", q)
        for name, arr in (("v", v), ("a", a), ("adj_tau", adj_tau), ("adj_q", adj_q), ("adj_v", adj_v)):
            self.check_state(name, arr, b)
        self.check_state("adj_a", adj_a, b)
        s = self.n_seeds
        ws = self.eval_network(q)
        self._zero_adjoints(ws)
        lz, ljz, _, _, v_row = self._heads(ws)
        adj_lz, adj_ljz, adj_vjz = self._adj_heads(ws)
        if self.kind == "lagrangian":
            args = [lz, ljz, v_row, self._hyper, v, a, adj_tau, ws.ld, ws.vec]
            args += [adj_lz, adj_ljz, adj_vjz, adj_v, adj_a]
            self._launch("lag_inverse_bwd_kernel", (s, b), args)
        else:  # tau = pdot - pdot_free: adj_pdot += adj_tau; pdot_free gets -adj_tau
            self._launch("accumulate_kernel", K.elementwise_dim(s, b), [adj_tau, 1.0, adj_a])
            neg = ws.adj_tau
            self._zero(neg)
            self._launch("accumulate_kernel", K.elementwise_dim(s, b), [adj_tau, -1.0, neg])
            junk = ws.adj_q
            self._zero(junk)
            args = [
                lz,
                ljz,
                v_row,
                self._hyper,
                v,
                ws.zeros,
                neg,
                ws.vec,
                adj_lz,
                adj_ljz,
                adj_vjz,
                adj_v,
                junk,
            ]
            self._launch("ham_forward_bwd_kernel", (s, b), args)
        self._network_vjp(q, ws, adj_q)
