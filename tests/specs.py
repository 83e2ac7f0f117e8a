"""Small specs shared by test files (import as ``from specs import ...``)."""

from __future__ import annotations

from typing import Any

from certify.control.systems import get_system


def small_paper_spec() -> dict[str, Any]:
    """The paper's case study on 30 points, 2000 realizations on a 21×21 grid (≈ 5 s)."""
    return get_system("paper").spec(
        N=30,
        seed=11,
        gp={"restarts": 1},
        bound={"beta": [3.5, 3.5]},
        montecarlo={"realizations": 2000, "grid": [21, 21], "seed": 0},
        validation={"starts": 0},
    )
