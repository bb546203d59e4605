"""Emulated hardware-in-the-loop: clocked 500 Hz loop, sensor/actuator blocks, controllers, MCAP.

The names of ``__all__`` are the package's front door; the emulator is its functions (there is no
emulator object): :func:`default_hardware` (the blocks of one system), :func:`make_controller`,
:func:`run_episode` (the closed loop), :func:`record` (an episode to MCAP), :func:`replay` (a recording's
sensor stream through a controller). Each name's module is imported on first access (PEP 562), so
reading an MCAP file does not import the controllers' or the pipeline's scipy.

Modules:
- :mod:`hil_emulator.protocol`: the block protocol (declared ports, explicit state, ``reset``,
  ``update(tick, inputs) -> outputs``) and the controller protocol.
- :mod:`hil_emulator.blocks`: encoder, sensor link (delay/drops/jitter), velocity filter, actuator
  (saturation, dead-band, delay) with its motor law (QUBE DC motor / IP02 / torque), Karnopp-Stribeck
  friction, safety.
- :mod:`hil_emulator.clock`: the controller's clock (virtual: modelled latency, the default; or wall).
- :mod:`hil_emulator.plant`: the plant (any DynamicsModel, RK4 substeps, stick-slip per substep).
- :mod:`hil_emulator.controllers`: PD + inverse-dynamics feed-forward; energy swing-up + LQR.
- :mod:`hil_emulator.loop`: the tick order (``run_tick``, once), the plant and controller stages,
  ``run_episode``.
- :mod:`hil_emulator.hardware`: the blocks per system (``default_hardware``), ``make_controller``.
- :mod:`hil_emulator.models`: the controller's model from a name or a trained checkpoint.
- :mod:`hil_emulator.emulator`: ``record``, ``replay`` and ``replay_corpus`` (every recording of a folder).
- :mod:`hil_emulator.streams`: per-episode random streams drawn in chunks (the blocks' randomness).
- :mod:`hil_emulator.fleet` / :mod:`hil_emulator.fleet_controllers` / :mod:`hil_emulator.fleet_newton`:
  fleet mode (E episodes stepped together on arrays: the blocks' laws, the batched float64 tree plant
  or Newton's replicated worlds, batched controllers); :mod:`hil_emulator.campaign`: randomised
  hardware and faults per episode from TOML; :mod:`hil_emulator.faults`: the injected faults.
- :mod:`hil_emulator.mcap_writer` / :mod:`hil_emulator.mcap_io` / :mod:`hil_emulator.mcap_salvage`:
  MCAP writer, strict reader, salvage.
- :mod:`hil_emulator.pipeline`: MCAP -> zero-phase low-pass -> finite differences -> data set.
- :mod:`hil_emulator.errors`: the user-facing errors (all :class:`sim.errors.DelanError`).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {  # submodule: the names it exports, imported on first access
    "blocks": (
        "Actuator",
        "Encoder",
        "MotorLaw",
        "Safety",
        "SensorLink",
        "StickSlipFriction",
        "VelocityFilter",
    ),
    "clock": ("ControllerClock", "LatencyModel"),
    "controllers": (
        "CosineReference",
        "EnergySwingUpController",
        "InverseDynamicsController",
        "SwingUpGains",
        "ZeroController",
        "wam_reference",
    ),
    "campaign": ("Campaign", "episode", "episode_hardware", "load_campaign", "schedule", "wilson"),
    "emulator": ("RecordedSensors", "ReplayResult", "record", "replay", "replay_corpus"),
    "errors": (
        "EnergyNotAvailableError",
        "HilConfigError",
        "HilError",
        "McapCRCError",
        "McapCorruptError",
        "McapNonFiniteError",
        "McapReadError",
        "McapSchemaError",
        "McapTimeOrderError",
        "McapTruncatedError",
        "ModelMismatchError",
    ),
    "faults": ("Fault", "FaultSchedule"),
    "fleet": ("FleetHardware", "FleetResult", "run_fleet"),
    "fleet_controllers": ("fleet_controller",),
    "fleet_newton": ("NewtonFleetPlant",),
    "hardware": ("Hardware", "default_hardware", "make_controller"),
    "loop": ("ControllerStage", "EpisodeResult", "Loop", "PlantBlock", "run_episode", "run_tick"),
    "mcap_io": ("LENIENT_SCHEMAS", "TICK_NS", "TOPIC_SCHEMAS", "McapLog", "McapMessage", "read_mcap"),
    "mcap_writer": ("McapLogWriter",),
    "mcap_salvage": ("SalvageReport", "salvage"),
    "models": ("load_model", "resolve_model"),
    "pipeline": ("mcap_to_dataset", "save_mcap_dataset"),
    "plant": ("Plant",),
    "protocol": ("Block", "Controller", "ReportingController"),
    "supervisor": ("UncertaintySupervisor",),
}
_ORIGIN = {name: module for module, names in _LAZY.items() for name in names}

__all__ = sorted(_ORIGIN)


def __getattr__(name: str) -> Any:
    if name not in _ORIGIN:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_ORIGIN[name]}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
