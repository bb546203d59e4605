"""Training: stacked seeds = separate runs, resume = uninterrupted, checkpoints, NaN guard, config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learners.checkpoint import MAGIC, load_checkpoint
from learners.errors import CheckpointError, ConfigError, DatasetMismatchError, NonFiniteLossError
from learners.metrics import inverse_metrics
from learners.training import Trainer, load_trained, make_config

STACK_TOL = 1e-10  # stacked vs separate, float64
RESUME_TOL = 0.0  # resume is bit-exact
DELAN_TAU_NMSE = 1e-2  # structured DeLaN after TRAIN_STEPS full-batch steps on 256 noise-free samples
TRAIN_STEPS = 300
SEEDS = [3, 5, 7]
REFINE_GAIN = 10.0  # L-BFGS refinement lowers the held-out tau nMSE of a short Adam run at least this much
ROSENBROCK_TOL = 1e-8  # stacked L-BFGS reaches the minimiser of shifted Rosenbrock functions


def _data(n=48, seed=0):
    import sim

    truth = sim.load_system("pendulum2", damping=False).analytic()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    qd = rng.uniform(-2, 2, (n, 2))
    qdd = rng.uniform(-3, 3, (n, 2))
    tau = truth.inverse(q, qd, qdd)
    H = truth.mass_matrix(q)
    p = np.einsum("bij,bj->bi", H, qd)
    # pdot = H qdd + Hdot qd (central difference of H along qd)
    h = 1e-6
    hdot = (truth.mass_matrix(q + h * qd) - truth.mass_matrix(q - h * qd)) / (2 * h)
    pdot = np.einsum("bij,bj->bi", H, qdd) + np.einsum("bij,bj->bi", hdot, qd)
    return dict(q=q, qd=qd, qdd=qdd, tau=tau, p=p, pdot=pdot)


def _cfg(model, seeds, **kw):
    base = dict(
        model=model,
        seeds=seeds,
        epochs=2,
        batch_size=16,
        width=8,
        depth=2,
        lr=1e-2,
        dtype="float64",
        continuous=[True, True],
        progress=False,
        val_every=0,
    )
    base.update(kw)
    return make_config("pendulum2", **base)


def _params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize(
    "name", ["delan-structured", "hnn-structured", "delan-blackbox", "hnn-blackbox", "ffnn"]
)
def test_stacked_seeds_equal_separate_runs(name):
    data = _data()
    stacked = Trainer(_cfg(name, SEEDS), data)
    stacked.run()
    ps = _params(stacked.model)
    for i, s in enumerate(SEEDS):
        alone = Trainer(_cfg(name, [s]), data)
        alone.run()
        for k, v in _params(alone.model).items():
            if v.dim() == 0 or v.shape[0] != 1 or ps[k].shape[0] != len(SEEDS):
                continue  # buffers without a seed axis (input scales)
            assert (ps[k][i] - v[0]).abs().max().item() < STACK_TOL, f"{k} of seed {s}"
    # and the seeds really trained differently (own init and data order)
    first = next(k for k in ps if ps[k].dim() > 1 and ps[k].shape[0] == len(SEEDS))
    assert not torch.allclose(ps[first][0], ps[first][1])


def test_resume_equals_uninterrupted_run(tmp_path):
    data = _data()
    full = Trainer(_cfg("delan-structured", SEEDS, epochs=4), data)
    full.run()
    part = Trainer(_cfg("delan-structured", SEEDS, epochs=2), data, checkpoint_path=tmp_path / "a.ckpt")
    part.run()
    resumed = Trainer(_cfg("delan-structured", SEEDS, epochs=4), data, checkpoint_path=tmp_path / "a.ckpt")
    resumed.resume()
    assert resumed.epoch == 2
    resumed.run()
    for k, v in _params(full.model).items():
        assert (v - _params(resumed.model)[k]).abs().max().item() <= RESUME_TOL, k
    assert resumed.history["train_loss"] == full.history["train_loss"]


def test_checkpoint_holds_config_hash_optimizer_and_rng(tmp_path):
    data = _data()
    tr = Trainer(_cfg("ffnn", SEEDS), data, checkpoint_path=tmp_path / "c.ckpt")
    tr.run()
    ck = load_checkpoint(tmp_path / "c.ckpt", expected_dataset_hash=tr.hash)
    assert ck["epoch"] == 2 and ck["config"]["seeds"] == SEEDS and len(ck["rng_states"]) == 3
    assert ck["optimizer_state"]["state"]
    model, _ = load_trained(tmp_path / "c.ckpt")
    q = data["q"][:5]
    np.testing.assert_array_equal(model.dynamics().inverse(q, q, q), tr.model.dynamics().inverse(q, q, q))


@pytest.mark.parametrize("damage", ["truncate", "flip", "header", "empty"])
def test_corrupt_checkpoints_are_refused(tmp_path, damage):
    data = _data()
    path = tmp_path / "c.ckpt"
    Trainer(_cfg("ffnn", [0], epochs=1), data, checkpoint_path=path).run()
    raw = path.read_bytes()
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":
        raw = raw[:-100] + bytes([raw[-100] ^ 0xFF]) + raw[-99:]
    elif damage == "header":
        raw = b"PK" + raw[len(MAGIC) :]
    else:
        raw = b""
    path.write_bytes(raw)
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    with pytest.raises(CheckpointError):
        Trainer(_cfg("ffnn", [0], epochs=2), data, checkpoint_path=path).resume()


def test_missing_checkpoint_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.ckpt")


def test_resume_on_another_dataset_is_refused(tmp_path):
    path = tmp_path / "c.ckpt"
    Trainer(_cfg("ffnn", [0], epochs=1), _data(seed=0), checkpoint_path=path).run()
    with pytest.raises(DatasetMismatchError, match="data set"):
        Trainer(_cfg("ffnn", [0], epochs=2), _data(seed=1), checkpoint_path=path).resume()


def test_nonfinite_loss_names_epoch_and_seed_and_keeps_last_checkpoint(tmp_path):
    data = _data()
    path = tmp_path / "c.ckpt"
    tr = Trainer(_cfg("ffnn", SEEDS, epochs=2, checkpoint_every=1), data, checkpoint_path=path)
    tr.run()
    with torch.no_grad():
        tr.model.inverse_net.weights[0][1] = float("nan")  # poison seed index 1 (seed 5)
    tr.cfg.epochs = 4
    with pytest.raises(NonFiniteLossError, match=r"epoch 3 .*seed\(s\) \[5\]") as exc:
        tr.run()
    assert exc.value.epoch == 3 and exc.value.seeds == [5]
    ck = load_checkpoint(path)
    assert ck["epoch"] == 2
    assert all(torch.isfinite(v).all() for v in ck["model_state"].values())


def test_toml_config_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[train]\nmodel = "ffnn"\nepochs = 7\nlr = 0.002\n')
    cfg = make_config("pendulum2", path, epochs=9)
    assert (cfg.model, cfg.epochs, cfg.lr, cfg.width, cfg.activation, cfg.batch_size) == (
        "ffnn",
        9,
        0.002,
        64,
        "tanh",
        512,
    )
    assert make_config("cartpole").width == 256 and make_config("cartpole").activation == "softplus"
    path.write_text("[train]\nwidht = 3\n")
    with pytest.raises(ConfigError, match="widht"):
        make_config("pendulum2", path)


def test_structured_delan_reaches_tau_nmse_within_budget():
    """256 noise-free samples, full-batch Adam, a fixed budget of steps: held-out tau nMSE below 1e-2."""
    train, test = _data(256, seed=0), _data(256, seed=1)
    cfg = _cfg("delan-structured", [0], epochs=TRAIN_STEPS, batch_size=256, width=32, lr=1e-2, loss="inverse")
    tr = Trainer(cfg, train)
    before = inverse_metrics(tr.model, test)["tau_nmse"][0]
    tr.run()
    m = inverse_metrics(tr.model, test)
    assert before > 0.1
    assert m["tau_nmse"][0] < DELAN_TAU_NMSE


def test_cli_train_then_evaluate(tmp_path, capsys):
    from experiments.cli import main

    out = tmp_path / "run"
    args = [
        "train",
        "--model",
        "ffnn",
        "--dataset",
        "character",
        "--seeds",
        "2",
        "--epochs",
        "2",
        "--lr-schedule",
        "cosine",
        "--lr-min",
        "1e-4",
        "--refine-iters",
        "2",
        "--out",
        str(out),
    ]
    assert main(args + ["--no-progress"]) == 0
    assert (out / "model.ckpt").is_file()
    ck = load_checkpoint(out / "model.ckpt")
    assert ck["config"]["refine_iters"] == 2 and ck["config"]["lr_schedule"] == "cosine"
    assert len(ck["history"]["refine_loss"]) == 2
    assert (
        main(
            ["evaluate", str(out / "model.ckpt"), "--dataset", "character", "--out", str(tmp_path / "m.json")]
        )
        == 0
    )
    import json

    m = json.loads((tmp_path / "m.json").read_text())
    assert len(m["tau_nmse"]["per_seed"]) == 2
    (out / "model.ckpt").write_bytes(b"garbage")
    assert main(["evaluate", str(out / "model.ckpt"), "--dataset", "character"]) == 2
    assert "CheckpointError" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["ffnn"])  # a cheap right-hand side; the loss itself is model-generic
def test_multistep_loss_trains_on_trajectory_windows(name):
    """Windows of consecutive samples of one unactuated trajectory; the k-step loss decreases."""
    import sim

    truth = sim.load_system("pendulum2", damping=False).analytic()
    from sim.integrate import rollout_rk4

    q, qd = rollout_rk4(truth, np.array([[0.5, 0.3]]), np.zeros((1, 2)), np.zeros((1, 30, 2)), 0.02, 2)
    q, qd = q[0], qd[0]
    p = np.einsum("bij,bj->bi", truth.mass_matrix(q), qd)
    data = dict(q=q, qd=qd, p=p, qdd=np.zeros_like(q), tau=np.zeros_like(q), traj_id=np.zeros(len(q), int))
    cfg = _cfg(name, [0, 1], epochs=10, batch_size=32, loss="multistep", multistep_k=3, dt=0.02)
    tr = Trainer(cfg, data)
    assert tr.train_t["q"].shape == (len(q) - 3, 4, 2)
    tr.run()
    first, last = np.array(tr.history["train_loss"][0]), np.array(tr.history["train_loss"][-1])
    assert (last < 0.5 * first).all()


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_multistep_loss_warp_adjoints_equal_torch_autograd(name):
    """The structured models' k-step loss runs in Warp; its loss and weight gradients equal autograd."""
    from learners.losses import inverse_weights, multistep_loss
    from learners.registry import build_model

    rng = np.random.default_rng(0)
    model = build_model(name, 2, [0, 1], width=8, depth=2, continuous=[True, True], dtype=torch.float64)
    S, B, k = 2, 5, 3
    q0, v0 = (torch.as_tensor(rng.normal(size=(S, B, 2))) for _ in range(2))
    tau, qt, vt = (torch.as_tensor(rng.normal(size=(S, B, k, 2))) for _ in range(3))
    w = {key: torch.as_tensor(v) for key, v in inverse_weights(_data()).items()}
    grads = []
    for use_warp in (True, False):
        model.zero_grad()
        loss = multistep_loss(model, q0, v0, tau, qt, vt, 0.02, w, substeps=2, use_warp=use_warp)
        loss.sum().backward()
        grads.append(
            (
                loss.detach(),
                [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in model.parameters()],
            )
        )
    (lw, gw), (lt, gt) = grads
    assert (lw - lt).abs().max().item() < STACK_TOL * max(1.0, lt.abs().max().item())
    for a, b in zip(gw, gt, strict=True):
        assert (a - b).abs().max().item() < STACK_TOL * max(1.0, b.abs().max().item())


# ---- learning-rate schedules and the stacked L-BFGS refinement -------------------------------------
@pytest.mark.parametrize("schedule", ["cosine", "exponential"])
def test_lr_schedule_runs_from_lr_to_lr_min(schedule):
    cfg = _cfg("ffnn", [0], epochs=11, lr=1e-2, lr_min=1e-4, lr_schedule=schedule)
    lrs = [cfg.lr_at(e) for e in range(cfg.epochs)]
    assert lrs[0] == pytest.approx(1e-2) and lrs[-1] == pytest.approx(1e-4)
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))
    tr = Trainer(cfg, _data())
    tr.run()
    assert tr.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)


def test_unknown_lr_schedule_is_refused():
    with pytest.raises(ConfigError, match="lr_schedule"):
        _cfg("ffnn", [0], lr_schedule="linear")


def test_stacked_lbfgs_finds_each_seeds_minimum():
    """Seed s minimises its own shifted Rosenbrock function; all reach their own minimiser."""
    from learners.lbfgs import StackedLBFGS

    shift = torch.tensor([[1.0, 1.0], [-0.5, 2.0], [2.0, -1.0]], dtype=torch.float64)
    x = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)

    def closure():
        x.grad = None
        u = x - shift + 1.0  # minimum at u = (1, 1), i.e. x = shift
        f = (1 - u[:, 0]) ** 2 + 100 * (u[:, 1] - u[:, 0] ** 2) ** 2
        f.sum().backward()
        return f

    opt = StackedLBFGS([x], history=10)
    for _ in range(200):
        opt.step(closure)
    assert (x.detach() - shift).abs().max().item() < ROSENBROCK_TOL


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_refinement_stacked_equals_separate_runs(name):
    data = _data()
    stacked = Trainer(_cfg(name, SEEDS, refine_iters=15), data)
    stacked.run()
    ps = _params(stacked.model)
    for i, s in enumerate(SEEDS):
        alone = Trainer(_cfg(name, [s], refine_iters=15), data)
        alone.run()
        for k, v in _params(alone.model).items():
            if v.dim() == 0 or v.shape[0] != 1 or ps[k].shape[0] != len(SEEDS):
                continue
            assert (ps[k][i] - v[0]).abs().max().item() < STACK_TOL, f"{k} of seed {s}"


def test_refinement_on_a_subset_uses_the_same_samples_for_every_seed():
    data = _data()
    a = Trainer(_cfg("delan-structured", SEEDS, refine_samples=40), data)
    b = Trainer(_cfg("delan-structured", [7], refine_samples=40), data)
    sel = a.refine_indices()
    assert torch.equal(sel, b.refine_indices()) and sel.shape == (40,)
    assert torch.equal(sel, torch.unique(sel)) and int(sel.max()) < len(data["q"])
    want = a._loss(a.train_t, sel.expand(len(SEEDS), -1)).detach().double()
    assert torch.allclose(a._full_batch_closure()(), want, rtol=1e-12, atol=0.0)
    assert Trainer(_cfg("delan-structured", SEEDS), data).refine_indices().shape == (len(data["q"]),)


@pytest.mark.parametrize(("name", "memory"), [("hnn-blackbox", 200), ("ffnn", 200), ("delan-structured", 50)])
def test_model_prediction_preset_sets_each_models_lbfgs_memory(name, memory):
    """The full preset's per-model L-BFGS memory reaches the optimiser: its pair buffer holds that
    many (s, y) pairs per seed."""
    from experiments.model_prediction import full_preset, train_config

    cfg = train_config(full_preset(2), "character", name, progress=False)
    small = dict(width=8, epochs=0, refine_iters=3, dtype="float64")
    trainer = Trainer(dataclasses.replace(cfg, **small), _data())
    assert cfg.refine_history == memory and trainer._make_lbfgs().pairs.shape[1] == 2 * memory


def test_refinement_resume_equals_uninterrupted_run(tmp_path):
    data = _data()
    full = Trainer(_cfg("delan-structured", SEEDS, refine_iters=12), data)
    full.run()
    part = Trainer(_cfg("delan-structured", SEEDS, refine_iters=5), data, checkpoint_path=tmp_path / "r.ckpt")
    part.run()
    resumed = Trainer(
        _cfg("delan-structured", SEEDS, refine_iters=12), data, checkpoint_path=tmp_path / "r.ckpt"
    )
    resumed.resume()
    resumed.run()
    for k, v in _params(full.model).items():
        assert (v - _params(resumed.model)[k]).abs().max().item() <= RESUME_TOL, k
    assert resumed.history["refine_loss"] == full.history["refine_loss"]


def test_refinement_lowers_tau_nmse_far_below_adam():
    train, test = _data(256, seed=0), _data(256, seed=1)
    kw = dict(epochs=100, batch_size=256, width=32, lr=1e-2, loss="inverse")
    adam = Trainer(_cfg("delan-structured", [0], **kw), train)
    adam.run()
    refined = Trainer(_cfg("delan-structured", [0], refine_iters=150, **kw), train)
    refined.run()
    a = inverse_metrics(adam.model, test)["tau_nmse"][0]
    r = inverse_metrics(refined.model, test)["tau_nmse"][0]
    assert r * REFINE_GAIN < a, (a, r)


@pytest.mark.parametrize("actuator", ["whitebox", "blackbox"])
def test_friction_and_actuator_options_train_and_reload(tmp_path, actuator):
    """Config -> wrapped model -> training (penalty included) -> checkpoint -> the same wrapped model."""
    import sim

    truth = sim.load_system("pendulum2", damping=False).analytic()
    data = _data(64)
    data["tau"] = truth.inverse(data["q"], data["qd"], data["qdd"]) + 0.3 * data["qd"]  # viscous 0.3
    cfg = _cfg("delan-structured", [0, 1], friction=["viscous"], actuator=actuator, epochs=3)
    tr = Trainer(cfg, data, checkpoint_path=tmp_path / "f.ckpt")
    assert tr.model.friction is not None
    tr.run()
    model, _ = load_trained(tmp_path / "f.ckpt")
    q, qd, qdd = (torch.as_tensor(data[k][:8]) for k in ("q", "qd", "qdd"))
    a = tr.model.inverse_t(q, qd, qdd).detach()
    b = model.inverse_t(q, qd, qdd).detach()
    assert (a - b).abs().max().item() <= RESUME_TOL
    assert type(model) is type(tr.model) and model.config == tr.model.config


def test_budget_curve_records_held_out_metric_without_changing_training():
    """A monitor records the held-out tau nMSE at log-spaced steps of both phases; the weights are
    bit-identical to a run without it, and its last Adam point is the model after Adam."""
    from learners.metrics import budget_points, stacked_tau_nmse

    data, test = _data(), _data(n=32, seed=1)
    cfg = _cfg("delan-structured", SEEDS, epochs=6, refine_iters=5)
    plain = Trainer(cfg, data)
    plain.run()
    after_adam = Trainer(_cfg("delan-structured", SEEDS, epochs=6), data)
    after_adam.run()
    watched = Trainer(cfg, data, monitor=lambda m: stacked_tau_nmse(m, test), monitor_points=4)
    hist = watched.run()
    for k, v in _params(plain.model).items():
        assert (v - _params(watched.model)[k]).abs().max().item() == 0.0, k
    curve = hist["budget_curve"]
    assert [p[0] for p in curve["adam"]] == budget_points(6, 4) == [1, 2, 3, 6]
    assert [p[0] for p in curve["lbfgs"]][-1] == hist["refine_iters_done"]
    np.testing.assert_array_equal(curve["adam"][-1][1], stacked_tau_nmse(after_adam.model, test))
    np.testing.assert_array_equal(curve["lbfgs"][-1][1], stacked_tau_nmse(watched.model, test))
    assert all(len(p[1]) == len(SEEDS) for p in curve["adam"] + curve["lbfgs"])
