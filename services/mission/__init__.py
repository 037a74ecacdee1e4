"""Mission runs: the demo, recorders and reports."""
