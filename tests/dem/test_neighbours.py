"""The cell-list neighbour list against a brute-force minimum-image search."""

import numpy as np
import pytest

from dem._kernels.neighbours import build_half_list, image_shifts


def brute_force_pairs(position, radius, box, skin):
    """{(i, j): image code} of all pairs i < j within R_i + R_j + skin (minimum image)."""
    d = position[:, None, :] - position[None, :, :]
    shift = -np.rint(d / box)
    d += box * shift
    cut = radius[:, None] + radius[None, :] + skin
    i, j = np.nonzero(np.triu(np.einsum("ija,ija->ij", d, d) < cut**2, k=1))
    s = shift[i, j].astype(int) + 1
    return {(a, b): c for a, b, c in zip(i, j, s[:, 0] * 9 + s[:, 1] * 3 + s[:, 2])}


def listed_pairs(start, index, image):
    """{(i, j): image code of x_i - x_j}; a pair listed twice or with i >= j fails."""
    rows = np.repeat(np.arange(len(start) - 1), np.diff(start))
    pairs = {}
    for a, b, c in zip(rows, index.astype(int), image.astype(int)):
        assert a < b and (a, b) not in pairs
        pairs[(a, b)] = c
    return pairs


@pytest.mark.parametrize("box", [3.0, 5.0, 7.0, 9.0, 12.0])  # 1, 2, 3, 4, 5 cells a side
@pytest.mark.parametrize("sort_rows, parts", [(True, 1), (True, 7), (False, 1), (False, 7)])
def test_list_is_the_brute_force_set_with_its_images(box, sort_rows, parts):
    rng = np.random.default_rng(int(box * 10))
    n = 400
    radius = rng.uniform(0.5, 1.0, n)
    position = rng.uniform(0.0, box, (n, 3))
    # particles on the faces and corners, where the periodic images are decided
    edge = np.nextafter(box, 0.0)
    position[:8] = np.array([[0.0, 0.0, 0.0], [edge, 0.0, edge]] * 4)
    position[8:16, 1] = edge
    skin = 0.15
    start, index, image = build_half_list(position, radius, box, skin, sort_rows, parts)
    expected = brute_force_pairs(position, radius, box, skin)
    assert listed_pairs(start, index, image) == expected
    assert np.all(np.diff(start) >= 0) and start[-1] == len(index)
    if sort_rows:
        for i in range(n):
            assert np.all(np.diff(index[start[i] : start[i + 1]].astype(int)) > 0)
    # the image code turns x_i - x_j into the minimum-image branch vector
    rows = np.repeat(np.arange(n), np.diff(start))
    branch = position[rows] - position[index] + image_shifts(box)[image]
    assert np.all(np.abs(branch) <= box / 2 + 1e-12)


def test_clustered_packing_overflows_the_first_guess_and_is_retried():
    """All particles in one corner of a large box: the rows are far longer than the mean
    density predicts, so the parallel build must grow its scratch regions and retry."""
    rng = np.random.default_rng(5)
    box = 60.0
    position = rng.uniform(0.0, 6.0, (300, 3))
    radius = np.full(300, 0.8)
    start, index, image = build_half_list(position, radius, box, 0.1, True, 3)
    assert len(index) > 8 * len(radius)  # well beyond the first guess (~4 per particle)
    assert listed_pairs(start, index, image) == brute_force_pairs(position, radius, box, 0.1)
