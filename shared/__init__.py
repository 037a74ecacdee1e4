"""Valun shared library, the bottom layer: message schemas, Zenoh key space, bus, geodesy,
sea domain, mission clock, scenario configuration, the shared drift physics (drift), the
MAVLink link helpers (mavlink) and the camera image renderer (render). Services and
simulators import from here; nothing here imports a service or a simulator
(tests/test_layers.py). Only `bus` (Zenoh) and `mavlink` (UDP/TCP/serial) do I/O."""
