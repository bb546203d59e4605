"""Architecture spec and stacked-weights layout of the structured DeLaN / HNN models.

Shared by the Warp kernels and the torch side (``learners.reference`` documents the layout in
full). Parameters carry a leading seed axis ``S``: weights ``[S, out, in]``, biases ``[S, out]``.
"""

from __future__ import annotations

from dataclasses import dataclass

ACTIVATIONS = ("softplus", "tanh")
MAX_DOF = 7


@dataclass(frozen=True)
class MLPSpec:
    """Architecture of a structured model (shared by the torch reference and the Warp kernels).

    n_dof: degrees of freedom n (1..7). width/depth: hidden units per layer and hidden layers (>= 1).
    activation: "softplus" or "tanh" (ReLU has no second derivative and is refused).
    sincos: per joint, True for a continuous joint fed as (sin q, cos q); () means all False.
    alpha: softplus shift of the Cholesky diagonal. eps: offset on L's diagonal and on H (or H^-1).
    shared_trunk: one trunk with a joint (L, V) head, or separate L and V networks.
    """

    n_dof: int
    width: int = 64
    depth: int = 2
    activation: str = "softplus"
    sincos: tuple[bool, ...] = ()
    alpha: float = 1.0
    eps: float = 1e-2
    shared_trunk: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.n_dof <= MAX_DOF:
            raise ValueError(f"n_dof must be in 1..{MAX_DOF}, got {self.n_dof}")
        if self.width < 1 or self.depth < 1:
            raise ValueError(f"width and depth must be >= 1, got {self.width}, {self.depth}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.sincos == ():
            object.__setattr__(self, "sincos", (False,) * self.n_dof)
        object.__setattr__(self, "sincos", tuple(bool(s) for s in self.sincos))
        if len(self.sincos) != self.n_dof:
            raise ValueError(f"sincos needs {self.n_dof} entries, got {len(self.sincos)}")
        if self.eps <= 0.0:
            raise ValueError(f"eps must be > 0, got {self.eps}")

    @property
    def n_in(self) -> int:
        """Number of input features (n plus one per sin/cos joint)."""
        return self.n_dof + sum(self.sincos)

    @property
    def n_chol(self) -> int:
        """Number of Cholesky outputs m = n (n + 1) / 2."""
        return self.n_dof * (self.n_dof + 1) // 2


def net_names(spec: MLPSpec) -> list[str]:
    """Network prefixes in order: ["trunk"] or ["lnet", "vnet"]."""
    return ["trunk"] if spec.shared_trunk else ["lnet", "vnet"]


def head_size(spec: MLPSpec, net: str) -> int:
    """Rows of a network's head: m + 1 (trunk: l then V), m (lnet) or 1 (vnet)."""
    return {"trunk": spec.n_chol + 1, "lnet": spec.n_chol, "vnet": 1}[net]


def param_shapes(spec: MLPSpec) -> dict[str, tuple[int, ...]]:
    """Per-seed shapes (without the leading S) of every parameter, in ``param_names`` order."""
    shapes: dict[str, tuple[int, ...]] = {}
    for net in net_names(spec):
        fan_in = spec.n_in
        for k in range(spec.depth):
            shapes[f"{net}_w{k}"] = (spec.width, fan_in)
            shapes[f"{net}_b{k}"] = (spec.width,)
            fan_in = spec.width
        shapes[f"{net}_wh"] = (head_size(spec, net), spec.width)
        shapes[f"{net}_bh"] = (head_size(spec, net),)
    return shapes


def param_names(spec: MLPSpec) -> list[str]:
    """Parameter names in the canonical order (init draw order, Warp argument order)."""
    return list(param_shapes(spec))
