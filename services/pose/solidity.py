"""The solidity gate: a cloud too flat to be the visible surface of a solid fruit is refused.

A detector that mistakes a flat dark patch for a fruit (the demo detector calls a ChArUco board's
black squares blackberries) gives the pose stage a cloud that lies in a plane: its PCA flatness
sqrt(l3/l2) is the sensor's depth noise over the patch's in-plane spread. The visible half of a
solid is curved toward the camera, so its depth spread is a fixed share of its width whatever its
size. :func:`check_solid` compares the cloud's flatness with the crop profile's ``min_flatness``.

That bound is not picked between measured boards and berries: :func:`expected_min_flatness`
derives it from the crop's own geometry and the camera's noise, as the flatness of the flattest
view the pose stage gets of an unoccluded item. A spheroid seen broadside shows the cap of a ball
of its short semi-axis r (depth relief r, narrower in-plane spread r); the mask erosion takes a rim
of ``erosion_px`` pixels off its silhouette, most (in metres) at the far end of the working range,
so the cap seen reaches the polar angle alpha with sin(alpha) = (r - rim) / r; the cloud is
voxelised, so its points sample the cap's surface evenly by area; and the stereo depth noise
sigma_z adds to the variance along the view axis. An item seen end-on or tilted shows more depth
relief, so a flatter cloud is not an unoccluded item of that crop at that range. Lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.pose.pca import principal_axes

#: The rejection's name, as the pose service counts it (``skipped_flat_cloud`` in TargetSet timings).
FLAT_CLOUD = "flat_cloud"


@dataclass(frozen=True)
class FlatCloud:
    """A cloud refused by the gate: its flatness sqrt(l3/l2) and the profile's bound."""

    flatness: float
    min_flatness: float

    @property
    def reason(self) -> str:
        return (f"cloud is flat (PCA flatness {self.flatness:.3f} < {self.min_flatness:.3f}): "
                "not the surface of a solid item")


def check_solid(points: np.ndarray, min_flatness: float | None) -> FlatCloud | None:
    """None when the cloud (N, 3) metres, N >= 3, is as thick as a solid item's visible surface (or
    the crop has no gate, ``min_flatness`` None); else the :class:`FlatCloud` refusal."""
    if min_flatness is None:
        return None
    flatness = principal_axes(points).flatness
    return None if flatness >= min_flatness else FlatCloud(flatness, min_flatness)


def cap_flatness(radius_m: float, cap_sin: float, sigma_z_m: float = 0.0) -> float:
    """PCA flatness sqrt(l3/l2) of a spherical cap of ``radius_m`` seen along its axis, sampled
    evenly by area out to the polar angle alpha (``cap_sin`` = sin(alpha), 0 < cap_sin <= 1; 1 is
    the hemisphere), with depth noise of sd ``sigma_z_m`` along the axis.

    With c = cos(alpha), the height r cos(theta) is uniform on [r c, r] (Archimedes), so
    l3 = r^2 (1 - c)^2 / 12 + sigma_z^2 and, per in-plane axis, l2 = r^2 (1 - c)(2 + c) / 6."""
    if radius_m <= 0.0 or not 0.0 < cap_sin <= 1.0 or sigma_z_m < 0.0:
        raise ValueError(f"cap flatness needs radius > 0, 0 < sin(alpha) <= 1, sigma >= 0; got "
                         f"{radius_m}, {cap_sin}, {sigma_z_m}")
    c = math.sqrt(1.0 - cap_sin * cap_sin)
    r2 = radius_m * radius_m
    l3 = r2 * (1.0 - c) ** 2 / 12.0 + sigma_z_m * sigma_z_m
    l2 = r2 * (1.0 - c) * (2.0 + c) / 6.0
    return math.sqrt(l3 / l2)


def stereo_sigma_z(depth_m: float, fx_px: float, baseline_m: float, sigma_disparity_px: float) -> float:
    """Depth noise sd (m) of a stereo camera at ``depth_m``: z^2 sigma_d / (f B)."""
    return depth_m * depth_m * sigma_disparity_px / (fx_px * baseline_m)


def expected_min_flatness(width_m: float, erosion_px: int, depth_m: float, fx_px: float, baseline_m: float,
                          sigma_disparity_px: float) -> float:
    """The flatness of the flattest view of an unoccluded item ``width_m`` wide (its short axis,
    m) at ``depth_m`` (m, the far end of the working range), after a mask erosion of
    ``erosion_px`` pixels (focal length ``fx_px``) and with the stereo noise there (baseline m,
    disparity noise px): the crop profile's ``min_flatness``. ValueError when the erosion would
    leave nothing of the item at that depth."""
    r = width_m / 2.0
    rim = erosion_px * depth_m / fx_px
    if rim >= r:
        raise ValueError(f"an erosion of {erosion_px} px ({1000 * rim:.1f} mm at {depth_m} m) leaves nothing "
                         f"of a {1000 * width_m:.0f} mm item")
    sigma = stereo_sigma_z(depth_m, fx_px, baseline_m, sigma_disparity_px)
    return cap_flatness(r, (r - rim) / r, sigma)
