"""Fixtures of the bring-your-own-line tests: the synthetic film line of foil_line.py (not
R2R) and the service helpers of tests/service (servicekit)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "service"))
