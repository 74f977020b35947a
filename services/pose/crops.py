"""Crop profiles: everything known about a crop, as data (``deploy/crops/<name>.yaml``).

A new species is a new YAML file; :func:`load_crop` validates it against :class:`CropProfile`
and refuses unknown keys, so a typo never silently takes a default. Lengths are metres unless a
field name says otherwise (the flower regression of the reference study is in millimetres). The
pose stage reads the whole profile; the orchestrator reads the same file's ``harvest:`` block
(and ``item_length_m``) through :mod:`services.common.crops`, where the file's location and the
harvest block's model live.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from services.common.config import validation_problems
from services.common.crops import (CROPS_DIR, CropError, HarvestSequence, check_harvest_for_kind, crop_path,
                                   list_crops, read_crop_data)

__all__ = ["CROPS_DIR", "AxisConfidence", "CloudFilter", "CropError", "CropProfile", "Dimensions",
           "DirectionEvidence", "FitSettings", "PluckingLine", "crop_for_class", "list_crops", "load_crop",
           "load_crop_file", "parse_crop"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Dimensions(_Strict):
    """Known size of the item: ``length_m`` along the growth axis, ``width_m`` across it (metres);
    ``relative_sd`` is the spread of real items around them (fraction), used as the fit's prior."""

    length_m: float = Field(gt=0.0, le=0.5)
    width_m: float = Field(gt=0.0, le=0.5)
    relative_sd: float = Field(0.15, gt=0.0, le=2.0)


class CloudFilter(_Strict):
    """How a mask and depth become the item's cloud: mask erosion (pixels), voxel edge (metres),
    DBSCAN radius (metres) and minimum neighbours, the fewest points worth a pose, depth window."""

    erosion_px: int = Field(2, ge=0, le=50)
    voxel_m: float = Field(0.002, ge=0.0, le=0.05)
    dbscan_eps_m: float = Field(0.005, gt=0.0, le=0.1)
    dbscan_min_points: int = Field(4, ge=1, le=1000)
    min_points: int = Field(20, ge=5, le=100000)
    depth_min_m: float = Field(0.1, ge=0.0)
    depth_max_m: float = Field(2.0, gt=0.0, le=50.0)

    @model_validator(mode="after")
    def _range(self) -> "CloudFilter":
        if self.depth_max_m <= self.depth_min_m:
            raise ValueError("depth_max_m must exceed depth_min_m")
        return self


class FitSettings(_Strict):
    """Ellipsoid refinement: per-point residual sd (metres), iteration cap, whether the axis may
    turn during the refinement."""

    point_sd_m: float = Field(0.001, gt=0.0, le=0.05)
    max_iterations: int = Field(25, ge=1, le=1000)
    refine_axis: bool = True


class DirectionEvidence(_Strict):
    """Weights (log-odds) of the evidence that picks the growth axis's sign.

    ``gravity_weight``: an axis lying along the preferred direction (down for berries, up for
    flowers). ``stem_weight``: per square-root point of stem or peduncle found in the depth past
    one end, within ``stem_radius_m`` of the axis line and ``stem_search_m`` beyond the end.
    ``shape_weight``: per unit of width asymmetry between the halves (stem end wider).
    ``free_space_weight``: for the line past one end seen empty and past the other not.
    """

    gravity_weight: float = Field(1.5, ge=0.0, le=50.0)
    stem_weight: float = Field(1.0, ge=0.0, le=50.0)
    stem_search_m: float = Field(0.025, gt=0.0, le=0.5)
    stem_radius_m: float = Field(0.006, gt=0.0, le=0.1)
    shape_weight: float = Field(0.0, ge=0.0, le=50.0)
    free_space_weight: float = Field(0.0, ge=0.0, le=50.0)


class AxisConfidence(_Strict):
    """Elongation sqrt(l2/l1) (sqrt(l3/l2) for a disc) at which the axis is fully trusted and at
    which the cloud counts as round: the axis confidence falls linearly between them."""

    elongation_full: float = Field(0.7, gt=0.0, lt=1.0)
    elongation_none: float = Field(0.9, gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _order(self) -> "AxisConfidence":
        if self.elongation_none <= self.elongation_full:
            raise ValueError("elongation_none must exceed elongation_full")
        return self


class PluckingLine(_Strict):
    """Stem-cut depth below the apex from the flower diameter, in millimetres:
    ``h = slope * d + intercept_mm`` (the upper boundary line); the plain regression's intercept is
    kept for reference."""

    slope: float = Field(ge=0.0, le=10.0)
    intercept_mm: float = Field(ge=0.0, le=500.0)
    regression_intercept_mm: float | None = Field(None, ge=-500.0, le=500.0)

    def depth_m(self, diameter_m: float) -> float:
        """Stem-cut depth h in metres for a flower of diameter ``diameter_m`` metres."""
        return (self.slope * diameter_m * 1000.0 + self.intercept_mm) / 1000.0


class CropProfile(_Strict):
    """Everything any service needs to know about one crop: the pose stage's rules and, in
    ``harvest``, the orchestrator's sequence parameters. ``item_length_m`` (m) is the item's
    length along its growth axis as the harvest uses it: the offset of the pre-grasp point before
    T and the detach pull T -> T'."""

    name: str = Field(pattern=r"^[a-z0-9_\-]{1,64}$")
    kind: Literal["berry", "flower"]
    class_names: list[str] = Field(default_factory=list)
    #: ``major``: the first principal component is the growth axis (elongated items);
    #: ``normal``: the last one (flat flowers, whose growth axis is the corolla's normal).
    growth_axis: Literal["major", "normal"] = "major"
    direction_prior: Literal["down", "up"]
    #: Where gravity points in the image when no extrinsic is known: ``horizontal`` cameras
    #: (a bush seen from the side) have it along image +y, ``top_down`` ones along the optical axis.
    view_without_extrinsic: Literal["horizontal", "top_down"] = "horizontal"
    ellipsoid: bool = False
    dimensions: Dimensions
    item_length_m: float = Field(gt=0.0, le=0.5)
    plucking: PluckingLine | None = None
    cloud: CloudFilter = Field(default_factory=CloudFilter)
    fit: FitSettings = Field(default_factory=FitSettings)
    direction: DirectionEvidence = Field(default_factory=DirectionEvidence)
    axis_confidence: AxisConfidence = Field(default_factory=AxisConfidence)
    #: Solidity gate: a cloud whose PCA flatness sqrt(l3/l2) is below this is refused as flat
    #: (``flat_cloud``), not the surface of a solid item; None: no gate (flowers are flat). Derive
    #: it, do not tune it: :func:`services.pose.solidity.expected_min_flatness`.
    min_flatness: float | None = Field(None, gt=0.0, lt=1.0)
    harvest: HarvestSequence = Field(default_factory=HarvestSequence)

    @model_validator(mode="after")
    def _consistent(self) -> "CropProfile":
        if self.kind == "flower" and self.plucking is None:
            raise ValueError("a flower profile needs a 'plucking' line (h = slope * d + intercept_mm)")
        check_harvest_for_kind(self.kind, self.harvest)
        if self.ellipsoid and (self.kind != "berry" or self.growth_axis != "major"):
            raise ValueError("the spheroid fit is for berries whose growth axis is the major one")
        if self.min_flatness is not None and self.growth_axis == "normal":
            raise ValueError("min_flatness refuses flat clouds: a crop whose growth axis is its cloud's normal "
                             "(a flat flower) cannot have one")
        return self

    @property
    def semi_axes_m(self) -> tuple[float, float]:
        """Known semi-axes (a along the growth axis, b across it), metres."""
        return self.dimensions.length_m / 2.0, self.dimensions.width_m / 2.0


def parse_crop(data: dict, source: str = "<dict>") -> CropProfile:
    """Validate a crop profile mapping; :class:`CropError` names the field and the reason."""
    if not isinstance(data, dict):
        raise CropError(f"{source}: a crop profile is a mapping, got {type(data).__name__}")
    try:
        return CropProfile.model_validate(data)
    except ValidationError as exc:
        problems = validation_problems(exc)
        raise CropError(f"invalid crop profile {source}: {problems}") from None


def load_crop_file(path: str | Path) -> CropProfile:
    """Read and validate one crop profile YAML file."""
    return parse_crop(read_crop_data(path), str(path))


@functools.lru_cache(maxsize=64)
def _load_cached(name: str, crops_dir: str) -> CropProfile:
    return load_crop_file(crop_path(name, crops_dir))


def load_crop(crop: "str | CropProfile", crops_dir: str | Path | None = None) -> CropProfile:
    """A crop profile by name (``deploy/crops/<name>.yaml``, or ``crops_dir``), a path to a YAML
    file, or a profile passed through."""
    if isinstance(crop, CropProfile):
        return crop
    if not isinstance(crop, str) or not crop:
        raise CropError(f"a crop is a profile name or path, got {crop!r}")
    if crop.endswith((".yaml", ".yml")):
        return load_crop_file(crop)
    return _load_cached(crop, str(Path(crops_dir) if crops_dir else CROPS_DIR))


def crop_for_class(class_name: str, crops: dict[str, CropProfile]) -> CropProfile | None:
    """The profile whose name or ``class_names`` include a detector class name (case-insensitive)."""
    key = class_name.strip().lower()
    for profile in crops.values():
        if key == profile.name or key in (c.lower() for c in profile.class_names):
            return profile
    return None
