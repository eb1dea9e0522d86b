"""Where the real fixtures live (`../shared` beside the checkout) and skip markers for them."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
LMO = SHARED / "data" / "lmo"
DTU = SHARED / "data" / "dtu_scan24"
needs_lmo = pytest.mark.skipif(not (LMO / "test" / "000002").is_dir(),
                               reason=f"LM-O data not found at {LMO}")
needs_dtu = pytest.mark.skipif(not (DTU / "cameras.json").is_file(),
                               reason=f"DTU scan 24 not found at {DTU}")
