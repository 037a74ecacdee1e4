"""Sea simulator: truth currents, drifters with AIS, targets."""
