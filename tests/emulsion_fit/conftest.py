import os

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIXTURES = os.path.join(ROOT, "fixtures", "stacks")


@pytest.fixture
def small_pair_stack():
    """Five droplets in a row-and-pair arrangement, with known overlaps, no noise scatter."""
    from emulsion_fit.synth import synthesize

    c = np.array(
        [[5.0, 6.0, 5.0], [5.0, 6.0, 11.5], [5.0, 12.3, 8.0], [11.0, 9.0, 8.0], [11.5, 9.0, 14.5]]
    )
    r = np.array([3.4, 3.3, 3.5, 3.2, 3.4])
    stack, truth, attrs = synthesize(c, r, shape=(42, 95, 100), area_scatter=0.0, seed=2)
    return stack, truth
