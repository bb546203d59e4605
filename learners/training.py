"""Stacked-seed training: S seeds as one model, Adam + weight decay, checkpoints, resume.

Seeds are independent by construction: every weight tensor has a leading seed axis, seed ``s`` is
initialised from ``Generator(seed_s)`` and shuffles its data with its own generator (seeded
``seed_s + DATA_SEED_OFFSET``), the loss is ``sum_s loss_s`` and Adam / weight decay act element-wise
- so training S stacked seeds equals S separate runs (tested to 1e-10 in float64).

Defaults follow the paper's hyper-parameter table (:data:`SYSTEM_DEFAULTS`); any field of
:class:`TrainConfig` can come from a TOML file (``[train]`` table or top level) and CLI overrides.

Optional extras: a learning-rate schedule (``lr_schedule``: cosine or exponential decay to ``lr_min``,
a pure function of the epoch), a full-batch refinement of ``refine_iters`` stacked L-BFGS iterations
after the Adam epochs (:mod:`learners.lbfgs`; seeds stay independent, its state is checkpointed),
and friction / actuator models and a torque scale around the physics model (``friction``,
``actuator``, ``tau_scale``; :mod:`learners.models.actuation`, whose black-box actuator penalty is added
to the loss). ``tau_var_floor`` floors the per-joint torque variance of the inverse loss's weights
relative to the largest joint's (a passive joint's recorded torque is exactly zero: without a floor
its residual would dominate the loss).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from learners.checkpoint import dataset_hash, load_checkpoint, save_checkpoint
from learners.errors import (
    CheckpointError,
    CheckpointMismatchError,
    ConfigError,
    DatasetMismatchError,
    NonFiniteLossError,
)
from learners.lbfgs import StackedLBFGS
from learners.losses import LOSSES, compute_loss, inverse_weights
from learners.metrics import budget_points, floored_variance
from learners.models.base import StackedModel
from learners.registry import MODEL_NAMES, build_model
from sim.errors import DatasetError

DATA_SEED_OFFSET = 7_919_000
LR_SCHEDULES = ("constant", "cosine", "exponential")
ACTUATORS = ("whitebox", "blackbox")
FRICTION_TERMS = ("viscous", "coulomb", "stiction", "stribeck")
MAX_SEED = 2**32 - 1  # seeds are 0..MAX_SEED (numpy and torch generators accept them all)
DATA_ABS_MAX = 1e12  # largest |value| accepted in training data (SI units; float32 squares stay finite)
# fields a resumed run must share with its checkpoint: they fix the model's function and weights' shapes
RESUME_FIXED = (
    "model", "system", "seeds", "width", "depth", "activation", "dtype", "alpha", "eps", "continuous",
    "friction", "friction_v_eps", "friction_sign", "actuator", "tau_scale", "consistent",
)  # fmt: skip

# The paper's Table (hyper-parameters of DeLaN per system); lr 1e-4, weight decay 1e-5, Adam for all.
SYSTEM_DEFAULTS: dict[str, dict] = {
    "pendulum2": dict(width=64, depth=2, activation="tanh", batch_size=512),
    "cartpole": dict(width=256, depth=2, activation="softplus", batch_size=1024),
    "furuta": dict(width=128, depth=2, activation="softplus", batch_size=1024),
    "wam4": dict(width=128, depth=2, activation="softplus", batch_size=1024),
}


@dataclass
class TrainConfig:
    model: str = "delan-structured"
    system: str = "pendulum2"
    seeds: list[int] = field(default_factory=lambda: [0])
    width: int = 64
    depth: int = 2
    activation: str = "tanh"
    batch_size: int = 512
    lr: float = 1e-4
    weight_decay: float = 1e-5
    lr_schedule: str = "constant"  # constant, cosine, exponential (lr -> lr_min over the epochs)
    lr_min: float = 1e-6
    epochs: int = 1000
    loss: str = "auto"  # auto, inverse, forward, combined, hamiltonian, multistep
    multistep_k: int = 5  # multistep: predicted steps per window
    dt: float = 0.0  # multistep: sample period of the data (s)
    substeps: int = 1  # multistep: RK4 steps per sample
    dtype: str = "float32"
    alpha: float = 1.0  # softplus shift of the Cholesky diagonal (structured models)
    eps: float = 1e-2  # offset on the diagonal (structured models)
    continuous: list[bool] | None = None  # sin/cos feature per joint; None: from the system
    val_every: int = 10  # epochs between validation passes (0: never)
    patience: int = 0  # early stopping after this many validations without improvement (0: off)
    checkpoint_every: int = 0  # epochs between checkpoints (0: only at the end)
    refine_iters: int = 0  # full-batch stacked L-BFGS iterations after the Adam epochs (0: off)
    refine_history: int = 50  # L-BFGS memory (pairs)
    refine_chunk: int = 8192  # samples per forward/backward chunk of the full-batch loss
    refine_samples: int = 0  # L-BFGS on this many training samples (a fixed random subset; 0: all)
    progress: bool = True
    friction: list[str] = field(default_factory=list)  # viscous, coulomb, stiction, stribeck (learnable)
    friction_v_eps: float = 1e-2  # smoothing velocity of the Coulomb/stiction sign (rad/s or m/s)
    friction_sign: str = "tanh"  # its shape: tanh, or tanh3 (zero slope at rest; actuation.smooth_sign)
    friction_init: float = 1e-2  # initial value of every learned friction coefficient (model units)
    tau_scale: float = 1.0  # N m per model force unit of a physics model (actuation); 0: from the data
    tau_var_floor: float = 0.0  # inverse-loss weight of joint j: 1 / max(var_j(tau), floor max_k var_k)
    actuator: str = "whitebox"  # whitebox: u = tau_rb + f; blackbox: G(q) u = tau_rb + f
    actuator_penalty: float = 1e-2  # weight of |G - I|^2 (blackbox actuator)
    ridge: float = 1e-6  # sysid
    consistent: bool = False  # sysid: physically consistent fit

    def __post_init__(self) -> None:
        self._check_types()
        if self.model not in MODEL_NAMES:
            raise ConfigError(f"unknown model {self.model!r}; known: {', '.join(MODEL_NAMES)}")
        if isinstance(self.friction, str):
            self.friction = [t.strip() for t in self.friction.split(",") if t.strip()]
        if isinstance(self.seeds, int):
            self.seeds = list(range(self.seeds))
        self.seeds = [int(s) for s in self.seeds]
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be a non-empty list of distinct integers, got {self.seeds}")
        if self.loss not in LOSSES:
            raise ConfigError(f"unknown loss {self.loss!r}; known: {', '.join(LOSSES)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"unknown lr_schedule {self.lr_schedule!r}; known: {', '.join(LR_SCHEDULES)}")
        if not (0 < self.lr_min <= self.lr) and self.lr_schedule != "constant":
            raise ConfigError(f"lr_min must be in (0, lr], got lr_min={self.lr_min} lr={self.lr}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"dtype must be float32 or float64, got {self.dtype!r}")
        ints = ("width", "depth", "batch_size", "epochs", "refine_iters", "refine_history", "refine_chunk")
        for k in (*ints, "refine_samples"):
            if int(getattr(self, k)) < (0 if k in ("epochs", "refine_iters", "refine_samples") else 1):
                raise ConfigError(f"{k} must be positive, got {getattr(self, k)}")
        self._check_values()

    def _check_values(self) -> None:
        """Ranges, finiteness and names of every field (called by ``__post_init__``)."""
        from learners.nets import ACTIVATIONS

        bad_seeds = [s for s in self.seeds if not 0 <= s <= MAX_SEED]
        if bad_seeds:
            raise ConfigError(f"seeds must be in 0..{MAX_SEED}, got {bad_seeds}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"unknown activation {self.activation!r}; known: {', '.join(ACTIVATIONS)}")
        if self.actuator not in ACTUATORS:
            raise ConfigError(f"unknown actuator {self.actuator!r}; known: {', '.join(ACTUATORS)}")
        unknown = [t for t in self.friction if t not in FRICTION_TERMS]
        if unknown:
            raise ConfigError(f"unknown friction term(s) {unknown}; known: {', '.join(FRICTION_TERMS)}")
        from learners.models.actuation import SMOOTH_SIGNS

        if self.friction_sign not in SMOOTH_SIGNS:
            known = ", ".join(SMOOTH_SIGNS)
            raise ConfigError(f"unknown friction_sign {self.friction_sign!r}; known: {known}")
        positive = ("lr", "lr_min", "alpha", "eps", "friction_v_eps", "friction_init")
        non_negative = ("weight_decay", "dt", "actuator_penalty", "ridge", "tau_scale", "tau_var_floor")
        for k in (*positive, *non_negative):
            v = getattr(self, k)
            if not math.isfinite(v) or v < 0 or (k in positive and v == 0):
                need = "a positive" if k in positive else "a non-negative"
                raise ConfigError(f"{k} must be {need} finite number, got {v}")
        for k in ("val_every", "patience", "checkpoint_every"):
            if getattr(self, k) < 0:
                raise ConfigError(f"{k} must be >= 0, got {getattr(self, k)}")
        for k in ("multistep_k", "substeps"):
            if getattr(self, k) < 1:
                raise ConfigError(f"{k} must be >= 1, got {getattr(self, k)}")
        if self.continuous is not None and not all(isinstance(c, bool) for c in self.continuous):
            raise ConfigError(f"continuous must be a list of booleans, got {self.continuous!r}")

    def _check_types(self) -> None:
        """Each field of the type its annotation names (a TOML file or a caller may give any value);
        an int is accepted for a float field. Raises ConfigError naming the field."""
        for f in fields(self):
            value = getattr(self, f.name)
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            if kind.endswith("| None") and value is None:
                continue
            base = kind.removesuffix(" | None")
            if f.name == "friction" and isinstance(value, str):
                continue  # a comma-separated list, split below
            if f.name == "seeds" and _is_int(value):
                continue  # N seeds 0..N-1
            if not _type_ok(value, base):
                raise ConfigError(f"{f.name} must be of type {kind}, got {value!r}")
            if base == "float":
                setattr(self, f.name, float(value))
            elif base.startswith("list"):
                setattr(self, f.name, list(value))

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)

    def lr_at(self, epoch: int) -> float:
        """Learning rate of (0-based) ``epoch``: a pure function of the epoch, so resume is exact."""
        if self.lr_schedule == "constant" or self.epochs <= 1:
            return self.lr
        frac = min(max(epoch / (self.epochs - 1), 0.0), 1.0)
        if self.lr_schedule == "cosine":
            return self.lr_min + 0.5 * (self.lr - self.lr_min) * (1.0 + math.cos(math.pi * frac))
        return self.lr * (self.lr_min / self.lr) ** frac


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _type_ok(value, kind: str) -> bool:
    """Whether ``value`` is of the annotation ``kind`` (int, float, str, bool, list[int|bool|str])."""
    if kind.startswith("list["):
        item = kind.removeprefix("list[").removesuffix("]")
        return isinstance(value, list | tuple) and all(_type_ok(x, item) for x in value)
    if kind == "int":
        return _is_int(value)
    if kind == "float":
        return _is_int(value) or isinstance(value, float)
    return isinstance(value, {"str": str, "bool": bool}[kind])


def check_training_data(arrays: dict[str, np.ndarray], source: str = "training data") -> None:
    """Every 2-D array floating point, finite and within ``±DATA_ABS_MAX``, all with the same
    number of samples N >= 1 and DoF; raises DatasetError naming the array and the first bad index."""
    shapes = {}
    for key, value in arrays.items():
        a = np.asarray(value)
        if a.ndim != 2:
            continue
        if a.dtype.kind != "f":
            raise DatasetError(f"{source}: {key!r} must be floating point, got dtype {a.dtype}")
        bad = ~(np.abs(a) <= DATA_ABS_MAX)  # NaN fails the comparison too
        if bad.any():
            idx = [int(i) for i in np.argwhere(bad)[0]]
            raise DatasetError(
                f"{source}: {key!r} holds {a[tuple(idx)]!r} at index {idx}; values must be finite "
                f"and within ±{DATA_ABS_MAX:g} (SI units)"
            )
        shapes[key] = a.shape
    if "q" not in shapes:
        raise DatasetError(f"{source}: no 'q' array of shape [N, n]")
    if shapes["q"][0] == 0:
        raise DatasetError(f"{source}: no samples")
    odd = {k: list(v) for k, v in shapes.items() if v != shapes["q"]}
    if odd:
        raise DatasetError(f"{source}: arrays {odd} do not match q's shape {list(shapes['q'])}")


def make_config(system: str = "pendulum2", toml_path: str | Path | None = None, **overrides) -> TrainConfig:
    """System defaults, then the TOML file, then ``overrides`` (``None`` values are ignored)."""
    values: dict = {"system": system, **SYSTEM_DEFAULTS.get(system, {})}
    if toml_path is not None:
        try:
            with open(toml_path, "rb") as f:
                doc = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot read config {toml_path}: {exc}") from exc
        doc = doc.get("train", doc)
        values.update(doc)
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"unknown config key(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if values.get("system") != system and "width" not in overrides:
        pass
    return TrainConfig(**values)


def build_from_config(cfg: TrainConfig, n_dof: int) -> StackedModel:
    """The registry model of ``cfg``, wrapped with its friction / actuator options if any."""
    continuous = cfg.continuous if cfg.continuous is not None else None
    model = build_model(
        cfg.model,
        n_dof,
        cfg.seeds,
        width=cfg.width,
        depth=cfg.depth,
        activation=cfg.activation,
        continuous=continuous,
        dtype=cfg.torch_dtype,
        alpha=cfg.alpha,
        eps=cfg.eps,
        system=cfg.system,
        ridge=cfg.ridge,
        consistent=cfg.consistent,
    )
    if not cfg.friction and cfg.actuator == "whitebox" and cfg.tau_scale == 1.0:
        return model
    from learners.models.actuation import FrictionConfig, wrap_model

    friction = None
    if cfg.friction:
        opts = {f"init_{k}": cfg.friction_init for k in ("viscous", "coulomb", "stiction")}
        opts.update(v_eps=cfg.friction_v_eps, sign=cfg.friction_sign)
        friction = FrictionConfig.from_terms(cfg.friction, **opts)
    return wrap_model(
        model, friction, cfg.actuator, actuator_penalty=cfg.actuator_penalty, tau_scale=cfg.tau_scale
    )


class Trainer:
    """Trains a stacked model on ``train`` arrays (dict of ``[N, n]`` numpy arrays).

    ``run()`` returns the history dict: ``train_loss`` (per epoch, list of per-seed values),
    ``val_loss`` (list of ``(epoch, per-seed)``), ``epochs_done``. With a ``monitor`` (the model ->
    a per-seed metric ``[S]``, e.g. held-out torque nMSE) and ``monitor_points`` > 0 it also records
    ``budget_curve``: ``{"adam": [[epoch, per-seed], ...], "lbfgs": [[iteration, per-seed], ...]}``
    at ``monitor_points`` geometrically spaced steps of each phase (:func:`learners.metrics.budget_points`).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        train: dict[str, np.ndarray],
        val: dict[str, np.ndarray] | None = None,
        checkpoint_path: str | Path | None = None,
        model: StackedModel | None = None,
        monitor: Callable[[StackedModel], np.ndarray] | None = None,
        monitor_points: int = 0,
    ):
        self.cfg = cfg
        self.monitor, self.monitor_points = monitor, int(monitor_points) if monitor is not None else 0
        self.traj_id = None if "traj_id" not in train else np.asarray(train["traj_id"])
        self.train_np = {k: np.asarray(v) for k, v in train.items() if np.asarray(v).ndim == 2}
        self.val_np = (
            None if val is None else {k: np.asarray(v) for k, v in val.items() if np.asarray(v).ndim == 2}
        )
        check_training_data(self.train_np, "training data")
        if self.val_np is not None:
            check_training_data(self.val_np, "validation data")
            if self.val_np["q"].shape[1] != self.train_np["q"].shape[1]:
                raise DatasetError("validation data have another number of DoF than the training data")
        n_dof = self.train_np["q"].shape[1]
        self.model = model if model is not None else build_from_config(cfg, n_dof)
        self.model.fit_scales(self.train_np)
        self.hash = dataset_hash(self.train_np, self.val_np)
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        dt = cfg.torch_dtype if cfg.model != "sysid" else torch.float64
        self.train_t = {k: torch.as_tensor(v, dtype=dt) for k, v in self.train_np.items()}
        self.val_t = (
            None if self.val_np is None else {k: torch.as_tensor(v, dtype=dt) for k, v in self.val_np.items()}
        )
        weights = inverse_weights(self.train_np)
        if cfg.tau_var_floor > 0 and "tau" in self.train_np:  # e.g. a passive joint's zero torque
            weights["tau"] = 1.0 / floored_variance(self.train_np["tau"], cfg.tau_var_floor)
        self.weights = {k: torch.as_tensor(v, dtype=dt) for k, v in weights.items()}
        if cfg.loss == "multistep":
            if cfg.dt <= 0:
                raise ConfigError("the multistep loss needs the data's sample period: set dt > 0")
            self.train_t = self._windows(self.train_t, self.traj_id)
            self.val_t = None if self.val_t is None else self._windows(self.val_t, None)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = (
            torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay) if params else None
        )
        self.data_gens = [torch.Generator().manual_seed(s + DATA_SEED_OFFSET) for s in cfg.seeds]
        self.epoch = 0
        self.history: dict = {"train_loss": [], "val_loss": [], "epochs_done": 0}
        self.best_val = math.inf
        self.bad_checks = 0
        self.lbfgs: StackedLBFGS | None = None

    # ---- state -----------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "config": asdict(self.cfg),
            "dataset_hash": self.hash,
            "epoch": self.epoch,
            "model_name": self.model.name,
            "n_dof": self.model.n_dof,
            "model_state": self.model.state_dict(),
            "optimizer_state": self.optimizer.state_dict() if self.optimizer else {},
            "rng_states": [g.get_state() for g in self.data_gens],
            "history": self.history,
            "early_stopping": [self.best_val, self.bad_checks],
            "refine_state": None if self.lbfgs is None else self.lbfgs.state_dict(),
        }

    def save(self, path: str | Path | None = None) -> None:
        path = path or self.checkpoint_path
        if path is not None:
            save_checkpoint(path, self.state())

    def resume(self, path: str | Path | None = None) -> None:
        """Restore model, optimiser, data-order RNG and history; refuses another data set or model."""
        path = path or self.checkpoint_path
        ck = load_checkpoint(path, expected_dataset_hash=self.hash)
        if ck["config"]["model"] != self.cfg.model or ck["config"]["seeds"] != self.cfg.seeds:
            raise DatasetMismatchError(
                f"checkpoint {path} holds model {ck['config']['model']} seeds {ck['config']['seeds']}, "
                f"not {self.cfg.model} seeds {self.cfg.seeds}"
            )
        ours = asdict(self.cfg)
        differ = [k for k in RESUME_FIXED if k in ck["config"] and ck["config"][k] != ours[k]]
        if differ:
            both = ", ".join(f"{k}={ck['config'][k]!r} (now {ours[k]!r})" for k in differ)
            raise CheckpointMismatchError(
                f"checkpoint {path} was trained with {both}; resume with the checkpoint's values "
                "or start a new run"
            )
        try:
            self.model.load_state_dict(ck["model_state"])
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(
                f"checkpoint {path} does not fit the model: {str(exc).splitlines()[0]}"
            ) from None
        if self.optimizer is not None:
            self.optimizer.load_state_dict(ck["optimizer_state"])
        for g, s in zip(self.data_gens, ck["rng_states"], strict=True):
            g.set_state(s)
        self.epoch = int(ck["epoch"])
        self.history = ck["history"]
        self.best_val, self.bad_checks = ck.get("early_stopping", [math.inf, 0])
        if ck.get("refine_state") is not None:
            self._make_lbfgs().load_state_dict(ck["refine_state"])

    # ---- loop ------------------------------------------------------------------------------
    def _batch(self, data: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: v[idx] for k, v in data.items()}

    def _windows(self, data: dict[str, torch.Tensor], traj_id) -> dict[str, torch.Tensor]:
        """Consecutive windows of k + 1 samples within one trajectory: q, v [Nw, k+1, n], tau [Nw, k, n]."""
        k = self.cfg.multistep_k
        N = data["q"].shape[0]
        tid = np.zeros(N, dtype=np.int64) if traj_id is None else np.asarray(traj_id)
        starts = [i for i in range(N - k) if tid[i] == tid[i + k]]
        if not starts:
            raise ConfigError(f"no window of {k + 1} consecutive samples in the data set")
        idx = torch.as_tensor(starts)[:, None] + torch.arange(k + 1)[None]
        vkey = "p" if self.model.coords == "p" else "qd"
        return {"q": data["q"][idx], "v": data[vkey][idx], "tau": data["tau"][idx[:, :k]]}

    def _loss(
        self, data: dict[str, torch.Tensor], idx: torch.Tensor, stats: dict | None = None
    ) -> torch.Tensor:
        return self._batch_loss(self._batch(data, idx), stats)

    def _batch_loss(self, b: dict[str, torch.Tensor], stats: dict | None = None) -> torch.Tensor:
        """Per-seed loss ``[S]`` on the gathered batch ``b`` (each tensor ``[S, B, ...]``)."""
        reg = getattr(self.model, "regularizer", None)  # the black-box actuator's |G - I|^2 penalty
        if self.cfg.loss != "multistep":
            loss = compute_loss(self.cfg.loss, self.model, b, self.weights, stats)
            return loss if reg is None else loss + reg(b["q"])
        from learners.losses import multistep_loss

        q, v = b["q"], b["v"]
        loss = multistep_loss(
            self.model,
            q[:, :, 0],
            v[:, :, 0],
            b["tau"],
            q[:, :, 1:],
            v[:, :, 1:],
            self.cfg.dt,
            self.weights,
            self.cfg.substeps,
        )
        return loss if reg is None else loss + reg(q)

    def evaluate_loss(self, data: dict[str, torch.Tensor]) -> np.ndarray:
        """Per-seed loss on the whole of ``data`` (no parameter update)."""
        S = self.model.S
        N = next(iter(data.values())).shape[0]
        idx = torch.arange(N).expand(S, N)
        with torch.no_grad():
            loss = self._loss(data, idx)
        return loss.detach().double().numpy()

    def run(self) -> dict:
        cfg = self.cfg
        if cfg.model == "sysid":
            self.model.fit(self.train_np)
            self.epoch = cfg.epochs
            self.history["epochs_done"] = self.epoch
            self.save()
            return self.history
        N = self.train_t["q"].shape[0]
        bs = min(cfg.batch_size, N)
        n_batches = math.ceil(N / bs)
        bar = self._bar(self.epoch, cfg.epochs, "")
        for epoch in bar:
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr_at(epoch)
            perms = torch.stack([torch.randperm(N, generator=g) for g in self.data_gens])
            total = torch.zeros(self.model.S, dtype=torch.float64)
            for k in range(n_batches):
                idx = perms[:, k * bs : (k + 1) * bs]
                loss = self._loss(self.train_t, idx)
                bad = ~torch.isfinite(loss.detach())
                if bool(bad.any()):
                    seeds = [cfg.seeds[i] for i in torch.nonzero(bad).flatten().tolist()]
                    raise NonFiniteLossError(
                        f"non-finite {cfg.loss} loss at epoch {epoch + 1} (batch {k + 1}/{n_batches}) "
                        f"for seed(s) {seeds} of {cfg.model}; the last good checkpoint is kept"
                        + (f" at {self.checkpoint_path}" if self.checkpoint_path else ""),
                        epoch=epoch + 1,
                        seeds=seeds,
                    )
                self.optimizer.zero_grad(set_to_none=True)
                loss.sum().backward()
                self.optimizer.step()
                total += loss.detach().double() * idx.shape[1] / N
            self.epoch = epoch + 1
            self.history["train_loss"].append(total.tolist())
            self.history["epochs_done"] = self.epoch
            self._record("adam", self.epoch, cfg.epochs)
            post = {"loss": f"{total.mean().item():.3e}"}
            stop = False
            if self.val_t is not None and cfg.val_every and self.epoch % cfg.val_every == 0:
                vl = self.evaluate_loss(self.val_t)
                self.history["val_loss"].append([self.epoch, vl.tolist()])
                post["val"] = f"{vl.mean():.3e}"
                if vl.mean() < self.best_val:
                    self.best_val, self.bad_checks = float(vl.mean()), 0
                else:
                    self.bad_checks += 1
                    stop = cfg.patience > 0 and self.bad_checks >= cfg.patience
            bar.set_postfix(post)
            if cfg.checkpoint_every and self.epoch % cfg.checkpoint_every == 0:
                self.save()
            if stop:
                self.history["early_stopped"] = self.epoch
                break
        bar.close()
        if cfg.refine_iters and not self.history.get("early_stopped"):
            self._refine()
        self.save()
        return self.history

    def _record(self, phase: str, step: int, budget: int, final: bool = False) -> None:
        """Append the monitor's per-seed metric to the budget curve at the phase's chosen steps (and
        at a phase's early end)."""
        if not self.monitor_points or not (final or step in budget_points(budget, self.monitor_points)):
            return
        curve = self.history.setdefault("budget_curve", {"adam": [], "lbfgs": []})
        if curve[phase] and curve[phase][-1][0] == step:
            return
        values = np.asarray(self.monitor(self.model), dtype=np.float64)
        curve[phase].append([int(step), values.tolist()])

    def _bar(self, start: int, total: int, label: str):
        from tqdm import tqdm

        desc = f"{self.cfg.model} x{self.model.S}{label}"
        return tqdm(
            range(start, total),
            desc=desc,
            disable=not self.cfg.progress,
            initial=start,
            total=total,
            leave=False,
        )

    # ---- full-batch refinement -------------------------------------------------------------
    def _make_lbfgs(self) -> StackedLBFGS:
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.lbfgs = StackedLBFGS(params, history=self.cfg.refine_history)
        return self.lbfgs

    def refine_indices(self) -> torch.Tensor:
        """Training samples of the L-BFGS refinement: all, or ``refine_samples`` of them drawn once with
        a fixed generator (a property of the data set, the same for every seed; sorted)."""
        n_all = next(iter(self.train_t.values())).shape[0]
        k = self.cfg.refine_samples
        if k == 0 or k >= n_all:
            return torch.arange(n_all)
        perm = torch.randperm(n_all, generator=torch.Generator().manual_seed(0))
        return perm[:k].sort().values

    def _full_batch_closure(self):
        """Per-seed loss on the refinement samples, gradients accumulated chunk by chunk (the chunks
        gathered once: every evaluation reads the same samples)."""
        S = self.model.S
        sel = self.refine_indices()
        N = sel.shape[0]
        chunk = min(self.cfg.refine_chunk, N)
        chunks = [sel[a : min(a + chunk, N)].expand(S, -1) for a in range(0, N, chunk)]
        batches = [(self._batch(self.train_t, idx), idx.shape[1] / N) for idx in chunks]

        def closure() -> torch.Tensor:
            self.model.zero_grad(set_to_none=True)
            total = torch.zeros(S, dtype=torch.float64)
            for b, share in batches:
                loss = self._batch_loss(b) * share
                loss.sum().backward()
                total += loss.detach().double()
            return total

        return closure

    def _refine(self) -> None:
        """``refine_iters`` stacked L-BFGS iterations per seed on the refinement samples. Every seed
        stops at each budget point of the monitor (and at ``refine_iters``) until all have reached it,
        so the budget curve and the final model hold every seed at the same iteration count."""
        cfg = self.cfg
        opt = self.lbfgs or self._make_lbfgs()
        if not any(opt.trace) and self.history.get("refine_loss"):  # a checkpoint of the old optimiser
            opt.trace = [list(col) for col in zip(*self.history["refine_loss"], strict=True)]
        closure = self._full_batch_closure()
        points = budget_points(cfg.refine_iters, self.monitor_points) if self.monitor_points else []
        bar = self._bar(opt.n_iter, cfg.refine_iters, " L-BFGS")
        steps = 0
        for limit in sorted({p for p in points if p > opt.n_iter} | {cfg.refine_iters}):
            while not opt.idle(limit):
                loss = opt.step(closure, limit)
                steps += 1
                self._check_refine_loss(loss)
                bar.update(opt.progress() - bar.n)
                bar.set_postfix({"loss": f"{loss.mean().item():.3e}"})
                if cfg.checkpoint_every and steps % cfg.checkpoint_every == 0:
                    self.save()
            self.history["refine_loss"] = _trace_rows(opt.trace)
            self._record("lbfgs", opt.n_iter, cfg.refine_iters, final=opt.idle())
            if opt.idle():
                break
        bar.close()
        self.history["refine_iters_done"] = opt.n_iter
        self.history["refine_evaluations"] = opt.n_evals

    def _check_refine_loss(self, loss: torch.Tensor) -> None:
        bad = ~torch.isfinite(loss)
        if bool(bad.any()):
            seeds = [self.cfg.seeds[i] for i in torch.nonzero(bad).flatten().tolist()]
            raise NonFiniteLossError(
                f"non-finite {self.cfg.loss} loss in the L-BFGS refinement (iteration "
                f"{int(self.lbfgs.iterations.min()) + 1}) for seed(s) {seeds} of {self.cfg.model}; "
                "the last good checkpoint is kept",
                epoch=self.epoch,
                seeds=seeds,
            )


def _trace_rows(trace: list[list[float]]) -> list[list[float]]:
    """Per-iteration rows of per-seed losses from each seed's trace; a seed that stopped early
    (converged) repeats its last loss."""
    k = max((len(t) for t in trace), default=0)
    return [[t[min(i, len(t) - 1)] if t else float("nan") for t in trace] for i in range(k)]


def load_trained(path: str | Path, expected_dataset_hash: str | None = None) -> tuple[StackedModel, dict]:
    """Rebuild the model stored in a checkpoint; returns ``(model, checkpoint dict)``."""
    ck = load_checkpoint(path, expected_dataset_hash)
    try:
        cfg = TrainConfig(**ck["config"])
        model = build_from_config(cfg, int(ck["n_dof"]))
        model.load_state_dict(ck["model_state"])
    except (TypeError, KeyError, RuntimeError, ConfigError) as exc:
        raise CheckpointError(f"checkpoint {path} cannot be rebuilt: {str(exc).splitlines()[0]}") from None
    return model, ck
