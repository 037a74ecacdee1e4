"""Simulated UAVs: a MAVLink 2 multirotor with a camera (vehicle core, MAVLink adapter,
image renderer)."""
