"""Detection on anisotropic voxels and its refusals (constant image, wrong voxel size)."""

import numpy as np
import pytest

from emulsion_fit import StackError
from emulsion_fit.detection import detect_droplets, estimate_grey_levels
from emulsion_fit.stack_io import Stack


def test_detects_touching_droplets_with_sub_voxel_centres(small_pair_stack):
    # reference: synthesiser centres; voxels 0.4 x 0.2 x 0.2 um
    stack, truth = small_pair_stack
    d = detect_droplets(stack)
    assert len(d.radii_um) == len(truth["radii_um"])
    from scipy.spatial import cKDTree

    dist, j = cKDTree(truth["centres_um"]).query(d.centres_um)
    assert sorted(j) == list(range(len(truth["radii_um"])))
    assert np.max(dist) < 0.3
    assert np.max(np.abs(d.radii_um - truth["sphere_radii_um"][j])) < 0.2


def test_constant_image_is_refused():
    s = Stack(np.full((20, 30, 30), 77, np.uint8), (0.4, 0.2, 0.2))
    with pytest.raises(StackError, match="constant"):
        estimate_grey_levels(s)


def test_wrong_voxel_size_order_is_detected(small_pair_stack):
    # swapping dz and dx makes round droplets elongated in physical units
    stack, _ = small_pair_stack
    wrong = Stack(stack.image, (0.2, 0.2, 0.4), stack.psf_sigma_um)
    with pytest.raises(StackError, match="voxel_size_um"):
        detect_droplets(wrong)


def test_voxel_size_in_nanometres_is_refused():
    with pytest.raises(StackError, match="voxel_size_um"):
        Stack(np.zeros((8, 8, 8), np.uint8), (400, 200, 200))


@pytest.mark.parametrize("bad", [(0.4, 0.2), (0.4, -0.2, 0.2), (np.nan, 0.2, 0.2)])
def test_malformed_voxel_size_is_refused(bad):
    with pytest.raises(StackError, match="voxel_size_um"):
        Stack(np.zeros((8, 8, 8), np.uint8), bad)
