"""A fleet campaign: randomised hardware and injected faults per episode, from TOML, each episode
re-runnable alone from its seed.

Randomisation file (every table optional)::

    seed = 0                          # the campaign seed (episode e's seed: episode_seed(seed, e))
    [hardware]                        # hil_emulator.hardware.default_hardware options for every episode
    noise = true
    jitter_ns = 20000.0
    [randomize.mass]                  # a parameter: a distribution ...
    dist = "uniform"                  # uniform (low, high) | normal (mean, std) | lognormal (mean, sigma
    low = 0.9                         #   of the log) | integers (low, high, both included) | fixed (value)
    high = 1.1
    [randomize.sensor_delay]          # ... or a number: fixed
    dist = "integers"
    low = 0
    high = 2

Parameters (:data:`PARAMETERS`; scales are factors on the nominal value): ``mass`` (every link's mass,
first moment and inertia: a denser link), ``length`` (every link's COM distance, and its inertia about
the COM by the square: a stretched link; the joint offsets of the tree stay nominal), ``inertia`` (the
inertia about the COM), ``payload`` (the distal link's mass, first moment and inertia: a payload
rigidly attached to the end link, as a mass factor), ``damping`` (viscous), ``friction`` (stiction
and Coulomb levels), ``motor_resistance`` (the motor's R_m: gain and back-EMF), and absolute values
``noise_std`` (encoder noise, rad or m), ``sensor_delay`` (ticks, integer), ``drop_prob``, ``jitter_ns``.

Fault file: ``[[fault]]`` tables with the fields of :class:`hil_emulator.faults.Fault` plus
``probability`` (the fraction of episodes that get it, default 1) and ``start_s`` either a number or
``[low, high]`` (uniform per episode).

Every draw of episode e comes from ``numpy.random.default_rng(seed_e)`` in a fixed order (parameters by
name, then faults in file order), so :func:`episode` rebuilds episode e alone.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hil_emulator.errors import HilConfigError
from hil_emulator.faults import Fault, FaultSchedule
from hil_emulator.hardware import Hardware, default_hardware
from sim.kinematic_tree import body_params, split_body_params
from sim.rigid_body import RigidBodyModel, rigid_body_model

SCALES = ("mass", "length", "inertia", "payload", "damping", "friction", "motor_resistance")
ABSOLUTE = ("noise_std", "sensor_delay", "drop_prob", "jitter_ns")
PARAMETERS = SCALES + ABSOLUTE
DISTRIBUTIONS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("mean", "sigma"),
    "integers": ("low", "high"),
    "fixed": ("value",),
}
HARDWARE_OPTIONS = (
    "noise",
    "jitter_ns",
    "drop_prob",
    "sensor_delay_ticks",
    "actuator_delay_ticks",
    "friction",
)
EPISODE_SEED_STRIDE = 4096  # room for the blocks' derived seeds (encoder s, link s + 1, faults s + 1000 + i)
NOMINAL_R_M = {"dc_motor": 8.4, "ip02": 2.6}  # ohm (hil_emulator.blocks.MotorLaw.of_kind's defaults)
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def episode_seed(campaign_seed: int, e: int) -> int:
    """Episode e's seed: distinct episodes get disjoint ranges of derived block seeds."""
    return (int(campaign_seed) * 1_000_003 + int(e)) * EPISODE_SEED_STRIDE


@dataclass(frozen=True)
class Distribution:
    """A parameter's distribution (:data:`DISTRIBUTIONS`)."""

    dist: str
    args: tuple[float, ...]

    def draw(self, rng: np.random.Generator) -> float:
        a = self.args
        if self.dist == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.dist == "normal":
            return float(rng.normal(a[0], a[1]))
        if self.dist == "lognormal":
            return float(rng.lognormal(a[0], a[1]))
        if self.dist == "integers":
            return float(rng.integers(int(a[0]), int(a[1]) + 1))
        return float(a[0])


@dataclass(frozen=True)
class FaultSpec:
    """A fault of the file: the fault, the fraction of episodes that get it, its start range (s)."""

    fault: Fault
    probability: float = 1.0
    start_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class Campaign:
    """Randomised parameters (name -> :class:`Distribution`), hardware options, faults and the seed."""

    seed: int = 0
    randomize: dict[str, Distribution] = field(default_factory=dict)
    hardware: dict = field(default_factory=dict)
    faults: tuple[FaultSpec, ...] = ()


def _distribution(name: str, spec) -> Distribution:
    if isinstance(spec, int | float) and not isinstance(spec, bool):
        return Distribution("fixed", (float(spec),))
    if not isinstance(spec, dict) or "dist" not in spec:
        raise HilConfigError(
            f"randomize.{name}: give a number or a table with 'dist' ({', '.join(DISTRIBUTIONS)})"
        )
    kind = spec["dist"]
    if kind not in DISTRIBUTIONS:
        raise HilConfigError(f"randomize.{name}: unknown distribution {kind!r} ({', '.join(DISTRIBUTIONS)})")
    keys = DISTRIBUTIONS[kind]
    extra = set(spec) - {"dist", *keys}
    missing = [k for k in keys if k not in spec]
    if missing or extra:
        raise HilConfigError(
            f"randomize.{name}: a {kind} distribution takes {', '.join(keys)} (got {sorted(spec)})"
        )
    args = tuple(float(spec[k]) for k in keys)
    if not all(math.isfinite(x) for x in args):
        raise HilConfigError(f"randomize.{name}: the distribution's arguments must be finite, got {args}")
    if kind in ("uniform", "integers") and args[1] < args[0]:
        raise HilConfigError(f"randomize.{name}: high < low ({args})")
    if kind in ("normal", "lognormal") and args[1] < 0:
        raise HilConfigError(f"randomize.{name}: the spread must be >= 0, got {args[1]}")
    return Distribution(kind, args)


def _fault(i: int, spec) -> FaultSpec:
    if not isinstance(spec, dict):
        raise HilConfigError(f"fault {i}: a [[fault]] table expected")
    spec = dict(spec)
    prob = float(spec.pop("probability", 1.0))
    if not 0.0 <= prob <= 1.0:
        raise HilConfigError(f"fault {i}: probability must be in [0, 1], got {prob}")
    start = spec.get("start_s", 0.0)
    rng = None
    if isinstance(start, list):
        if len(start) != 2 or not start[0] <= start[1]:
            raise HilConfigError(f"fault {i}: start_s as a range is [low, high], got {start}")
        rng = (float(start[0]), float(start[1]))
        spec["start_s"] = rng[0]
    known = set(Fault.__dataclass_fields__)
    unknown = set(spec) - known
    if unknown:
        raise HilConfigError(
            f"fault {i}: unknown field(s) {sorted(unknown)} (fields: {sorted(known)}, probability)"
        )
    try:
        return FaultSpec(Fault(**spec), prob, rng)
    except TypeError as exc:
        raise HilConfigError(f"fault {i}: {exc}") from None


def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise HilConfigError(f"{what} file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise HilConfigError(f"{what} file {path} is not valid TOML ({exc})") from None


def load_campaign(
    randomize: Path | None = None, faults: Path | None = None, seed: int | None = None
) -> Campaign:
    """The campaign of a randomisation file and a fault file (module docstring); ``seed`` overrides
    the file's. Raises HilConfigError naming the file and the entry for anything malformed."""
    doc = _read_toml(randomize, "randomisation") if randomize is not None else {}
    unknown = set(doc) - {"seed", "hardware", "randomize"}
    if unknown:
        raise HilConfigError(
            f"randomisation file: unknown table(s) {sorted(unknown)} (seed, hardware, randomize)"
        )
    rand = doc.get("randomize", {})
    bad = set(rand) - set(PARAMETERS)
    if bad:
        raise HilConfigError(
            f"randomize: unknown parameter(s) {sorted(bad)} (known: {', '.join(PARAMETERS)})"
        )
    hw = doc.get("hardware", {})
    bad = set(hw) - set(HARDWARE_OPTIONS)
    if bad:
        raise HilConfigError(
            f"hardware: unknown option(s) {sorted(bad)} (known: {', '.join(HARDWARE_OPTIONS)})"
        )
    fdoc = _read_toml(faults, "fault") if faults is not None else {}
    if set(fdoc) - {"fault"}:
        raise HilConfigError(f"fault file: only [[fault]] tables, got {sorted(set(fdoc) - {'fault'})}")
    return Campaign(
        seed=int(doc.get("seed", 0) if seed is None else seed),
        randomize={k: _distribution(k, rand[k]) for k in sorted(rand)},
        hardware=dict(hw),
        faults=tuple(_fault(i, f) for i, f in enumerate(fdoc.get("fault", []))),
    )


# ---------------------------------------------------------------------------------------------- episodes


@dataclass(frozen=True)
class Episode:
    """One episode of a campaign: its index, seed, drawn parameters and faults (with start times)."""

    index: int
    seed: int
    params: dict[str, float]
    faults: tuple[tuple[int, float], ...]  # (fault index in the campaign, start s)


def episode(campaign: Campaign, e: int) -> Episode:
    """Episode ``e``'s draws (module docstring)."""
    seed = episode_seed(campaign.seed, e)
    rng = np.random.default_rng(seed)
    params = {name: d.draw(rng) for name, d in campaign.randomize.items()}
    faults = []
    for i, fs in enumerate(campaign.faults):
        has = rng.random() < fs.probability
        start = fs.fault.start_s if fs.start_range is None else float(rng.uniform(*fs.start_range))
        if has:
            faults.append((i, start))
    return Episode(e, seed, params, tuple(faults))


def _scaled_theta(plant: RigidBodyModel, p: dict[str, float]) -> np.ndarray:
    tree = plant.tree
    theta = plant.theta.copy()
    bodies, _, damping = tree.split(theta)
    rows = bodies.reshape(tree.n_bodies, -1)
    s_m, s_l, s_i = p.get("mass", 1.0), p.get("length", 1.0), p.get("inertia", 1.0)
    for b in range(tree.n_bodies):
        if rows[b, 0] <= 0.0:
            continue
        m, c, i_c = split_body_params(rows[b])
        rows[b] = body_params(m * s_m, c * s_l, i_c * (s_m * s_l * s_l * s_i))
    rows[tree.body[-1]] *= p.get("payload", 1.0)  # the child of the last joint in processing order: a leaf
    damping *= p.get("damping", 1.0)
    return theta


def episode_hardware(system, campaign: Campaign, ep: Episode) -> tuple[Hardware, RigidBodyModel]:
    """Episode ``ep``'s hardware (default_hardware with the campaign's options, its seed and its
    drawn parameters) and its plant (the rigid-body model with the scaled parameters)."""
    p = ep.params
    opts = dict(campaign.hardware)
    if "sensor_delay" in p:
        opts["sensor_delay_ticks"] = int(p["sensor_delay"])
    for k in ("drop_prob", "jitter_ns"):
        if k in p:
            opts[k] = float(p[k])
    if "noise_std" in p:
        opts["noise"] = True
    try:
        hw = default_hardware(system, seed=ep.seed, **opts)
    except TypeError as exc:
        raise HilConfigError(f"hardware options: {exc}") from None
    if "noise_std" in p:
        enc = replace(hw.encoder, noise_std=np.full_like(hw.encoder.resolution, p["noise_std"]))
        hw = replace(hw, encoder=enc, link=replace(hw.link, encoder=enc))
    if "motor_resistance" in p and hw.actuator.kind in NOMINAL_R_M:
        act = hw.actuator
        hw = replace(
            hw, actuator=replace(act, R_m=(act.R_m or NOMINAL_R_M[act.kind]) * p["motor_resistance"])
        )
    if "friction" in p and hw.friction is not None:
        fr = hw.friction
        hw = replace(hw, friction=replace(fr, F_s=fr.F_s * p["friction"], F_c=fr.F_c * p["friction"]))
    plant = rigid_body_model(system)
    plant = RigidBodyModel(plant.tree, _scaled_theta(plant, p))
    return hw, plant


def schedule(campaign: Campaign, episodes: list[Episode], n: int, m: int) -> FaultSchedule:
    """The :class:`FaultSchedule` of these episodes (E = len(episodes))."""
    e = len(episodes)
    masks, starts = [], []
    for i in range(len(campaign.faults)):
        mask, start = np.zeros(e, dtype=bool), np.zeros(e)
        for k, ep in enumerate(episodes):
            for fi, s in ep.faults:
                if fi == i:
                    mask[k], start[k] = True, s
        masks.append(mask)
        starts.append(start)
    faults = [fs.fault for fs in campaign.faults]
    return FaultSchedule(e, faults, masks, starts, [ep.seed for ep in episodes], n, m)


def wilson(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % by default); (nan, nan) for no trials."""
    if trials == 0:
        return math.nan, math.nan
    p = successes / trials
    den = 1.0 + z * z / trials
    mid = (p + z * z / (2 * trials)) / den
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / den
    lo, hi = max(0.0, mid - half), min(1.0, mid + half)
    return min(lo, p), max(hi, p)  # the interval holds the rate (rounding at p = 0 or 1)
