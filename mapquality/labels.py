"""The one label encoding used everywhere (DESIGN.md, "Labels").

=====  ===============================  ===============
code   name                             colour (RGB)
=====  ===============================  ===============
0      unlabelled / unclassified        (150, 150, 150)
1      plausible                        (40, 90, 230)
2      suspicious: local mapping error  (220, 40, 40)
3      suspicious: missed loop closure  (30, 170, 60)
=====  ===============================  ===============
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Label(IntEnum):
    UNLABELLED = 0
    PLAUSIBLE = 1
    LOCAL_ERROR = 2
    LOOP_CLOSURE = 3


LABEL_NAMES: dict[int, str] = {
    0: "unlabelled",
    1: "plausible",
    2: "suspicious: local mapping error",
    3: "suspicious: missed loop closure",
}

LABEL_SHORT_NAMES: dict[int, str] = {0: "unlabelled", 1: "plausible", 2: "local error", 3: "loop closure"}

#: (4, 3) uint8, row = label code.
LABEL_COLORS: np.ndarray = np.array(
    [[150, 150, 150], [40, 90, 230], [220, 40, 40], [30, 170, 60]], dtype=np.uint8
)
LABEL_COLORS.setflags(write=False)

CLASSES: tuple[int, int, int] = (1, 2, 3)


def colors_for(labels: np.ndarray) -> np.ndarray:
    """Colours for label codes.

    Args:
        labels: (N,) integer label codes in 0..3; anything else is shown as unlabelled.

    Returns:
        (N, 3) uint8 RGB.
    """
    codes = np.asarray(labels)
    safe = np.where((codes >= 0) & (codes <= 3), codes, 0).astype(np.intp)
    return LABEL_COLORS[safe]
