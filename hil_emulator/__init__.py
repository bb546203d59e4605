"""Emulated hardware-in-the-loop: clocked 500 Hz loop, sensor/actuator blocks, controllers, MCAP.

Modules:
- :mod:`hil_emulator.blocks`: encoder, sensor link (delay/drops/jitter), velocity filter, actuator
  (saturation, dead-band, delay, QUBE DC motor / IP02 / torque), Karnopp-Stribeck friction, safety,
  deadline clock.
- :mod:`hil_emulator.plant`: the plant (any DynamicsModel, RK4 substeps, stick-slip per substep).
- :mod:`hil_emulator.controllers`: PD + inverse-dynamics feed-forward; energy swing-up + LQR.
- :mod:`hil_emulator.emulator`: the tick loop, ``record``, ``replay``, default hardware per system.
- :mod:`hil_emulator.mcap_io` / :mod:`hil_emulator.mcap_salvage`: MCAP writer, strict reader, salvage.
- :mod:`hil_emulator.pipeline`: MCAP -> zero-phase low-pass -> finite differences -> data set.
- :mod:`hil_emulator.errors`: the user-facing errors (all :class:`sim.errors.DelanError`).
"""
