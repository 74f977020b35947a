"""The solidity gate (services/pose/solidity.py): its closed-form cap flatness against sampled
caps, the blackberry profile's bound against its derivation from the profile and the twin's D415,
planes refused and solids passed, and the profile rules (no gate on a flat flower)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.crops import crop_path, read_crop_data
from services.pose.crops import CropError, load_crop, parse_crop
from services.pose.solidity import FlatCloud, cap_flatness, check_solid, expected_min_flatness, stereo_sigma_z
from services.twin.render.cameras import PROFILES

#: Far end of the D415's working range in the cell (m): the twin's camera stands 0.5-0.6 m from
#: the berries, inside the 0.3-0.6 m range the scene documents (services/twin/scene.py, CameraSpec).
WORKING_RANGE_FAR_M = 0.6


def _area_sampled_cap(r, cap_sin, sigma, n, rng):
    """Points spread evenly by area over a spherical cap seen along +z, depth noise sigma (m)."""
    c = math.sqrt(1.0 - cap_sin**2)
    cos_t = rng.uniform(c, 1.0, n)  # Archimedes: area is uniform in the height
    phi = rng.uniform(0.0, 2 * np.pi, n)
    sin_t = np.sqrt(1.0 - cos_t**2)
    pts = np.stack([r * sin_t * np.cos(phi), r * sin_t * np.sin(phi), -r * cos_t], axis=1)
    pts[:, 2] += rng.normal(0.0, sigma, n)
    return pts


@pytest.mark.parametrize("cap_sin,sigma", [(1.0, 0.0), (0.84, 0.0), (0.84, 0.0006), (0.5, 0.001)])
def test_cap_flatness_matches_a_sampled_cap(cap_sin, sigma):
    pts = _area_sampled_cap(0.012, cap_sin, sigma, 200_000, np.random.default_rng(1))
    vals = np.sort(np.linalg.eigvalsh(np.cov(pts.T)))[::-1]
    assert cap_flatness(0.012, cap_sin, sigma) == pytest.approx(math.sqrt(vals[2] / vals[1]), rel=0.01)


def test_the_hemisphere_is_half_as_thick_as_wide():
    assert cap_flatness(0.012, 1.0) == pytest.approx(0.5)
    assert cap_flatness(0.5, 1.0) == pytest.approx(0.5)  # size does not matter, shape does


def test_blackberry_bound_is_its_derivation():
    """The YAML's number is the derivation from the profile's width and erosion and the twin's
    D415 (focal length, baseline, disparity noise) at the far end of the working range."""
    crop = load_crop("blackberry")
    d415 = PROFILES["d415"]
    derived = expected_min_flatness(crop.dimensions.width_m, crop.cloud.erosion_px, WORKING_RANGE_FAR_M, d415.fx,
                                    d415.baseline_m, d415.sigma_disparity_px)
    assert crop.min_flatness == pytest.approx(derived, abs=5e-4)
    assert stereo_sigma_z(WORKING_RANGE_FAR_M, d415.fx, d415.baseline_m, d415.sigma_disparity_px) == pytest.approx(
        float(d415.sigma_z(WORKING_RANGE_FAR_M)))


def test_a_plane_is_refused_and_a_ball_passes():
    rng = np.random.default_rng(3)
    crop = load_crop("blackberry")
    xy = rng.uniform(-0.015, 0.015, (400, 2))
    plane = np.column_stack([xy, 0.5 + rng.normal(0.0, 0.001, 400)])  # a 30 mm square, 1 mm noise
    refused = check_solid(plane, crop.min_flatness)
    assert isinstance(refused, FlatCloud) and refused.flatness < crop.min_flatness
    assert "flat" in refused.reason
    ball = _area_sampled_cap(0.012, 1.0, 0.0006, 400, rng) + np.array([0.0, 0.0, 0.5])
    assert check_solid(ball, crop.min_flatness) is None
    assert check_solid(plane, None) is None  # no gate in the profile: nothing refused


def test_an_erosion_that_leaves_nothing_is_an_error():
    with pytest.raises(ValueError, match="leaves nothing"):
        expected_min_flatness(0.004, 10, 0.6, 924.0, 0.055, 0.08)
    with pytest.raises(ValueError):
        cap_flatness(0.012, 0.0)


def test_flowers_have_no_gate_and_cannot_be_given_one():
    for name in ("marigold", "pansy", "snapdragon"):
        assert load_crop(name).min_flatness is None
    data = read_crop_data(crop_path("marigold"))
    with pytest.raises(CropError, match="min_flatness"):
        parse_crop({**data, "min_flatness": 0.3}, "marigold+gate")
