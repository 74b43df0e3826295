"""Constants of the unit tests' fake map (conftest builds the fixtures on them)."""

GROUND_M = 10.0
