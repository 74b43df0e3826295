"""Flights against real PX4 SITL (SIH): the onboard tests' tiny city and flight checks are shared."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "onboard"))  # tinycity, flightcheck
