"""A sample at the field's border with nothing else to blame: the words say what to do
(the paper's strategy ended a square slab put back 3 mm off with only "the sample touches
the field of view's border")."""

from __future__ import annotations

import numpy as np

from server.devices.presets import PRESETS
from server.estimation.verify import border_words


def test_a_sample_at_the_border_gets_a_remedy() -> None:
    rng = np.random.default_rng(0)
    # A 1 mm blob of surface at the field's x = 0 edge, 0.8 mm deep: no plane spans the field.
    points = np.column_stack(
        [rng.uniform(0.0, 1.0, 500), rng.uniform(4.0, 5.0, 500), rng.normal(0.8, 0.01, 500)]
    )
    words = border_words(points, PRESETS["half"])
    assert words.startswith("the sample touches the field of view's border")
    assert "put it back nearer the middle of the field" in words
