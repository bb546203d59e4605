"""Emulated hardware-in-the-loop: clocked 500 Hz loop, sensor/actuator blocks, controllers, MCAP."""
