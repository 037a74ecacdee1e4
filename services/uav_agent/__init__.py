"""Per-UAV edge agent: MAVLink 2 link to the vehicle, mission state machine, guidance,
own safety, journal with in-order late delivery, tlog recording."""
