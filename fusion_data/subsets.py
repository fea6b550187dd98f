"""The lighting subsets of the paper (section V-B).

Every module that names a subset takes it from here, so the spelling and the
order (the paper's Table III columns) exist once.
"""

from __future__ import annotations

from typing import Literal, get_args

Subset = Literal["GL", "LL", "CD", "GL-D"]
"""GL good light, LL low light, CD complete darkness, GL-D a distractor only (no target)."""

SUBSETS: tuple[Subset, ...] = get_args(Subset)
