"""Acquisition: one MTi (serial port, pyserial URL, the emulator, or a replayed log) to the bus.

``driver``: the MT device over pyserial; ``emulator``: an emulated MTi on a pty with fault
injection; ``replay``: MT byte logs and foot-walk CSV as sample sources; ``service``: the
``magstep acquire`` process publishing ``imu`` and ``mag/raw``; ``cli``: ``magstep mt decode``,
``magstep emulate``, ``magstep acquire``.
"""
