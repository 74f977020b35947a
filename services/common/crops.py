"""Crop profile files, shared: where they live and the part every service reads the same way.

A crop is one YAML file, ``deploy/crops/<name>.yaml``, holding everything any service needs to
know about it: the pose stage's rules (validated by :class:`services.pose.crops.CropProfile`) and,
under ``harvest:``, the parameters of its harvest sequence (:class:`HarvestSequence`), read by the
orchestrator. Both read the same file through this module, so a value has one home. Pure: files
in, validated models out; failures are :class:`CropError` naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from schemas.gripper import MAX_TARGET_KPA, GripperAction
from services.common.config import read_yaml, validation_problems
from services.common.paths import shipped

#: Where the shipped crop profiles live (repository-relative, computed from this file).
CROPS_DIR = shipped("deploy/crops")

#: The harvest sequence each kind of crop follows (see ``services.orchestrator.sequence``).
SEQUENCE_OF_KIND = {"berry": "blackberry", "flower": "flower"}


class CropError(Exception):
    """A crop profile is missing, unreadable or invalid."""


class EndEffectorAction(BaseModel):
    """What cuts a flower: a gripper action (e.g. close the soft fingers by inflating to
    ``target_kpa`` kPa within ``timeout_s`` s), then optionally a pull along the growth axis to
    the detach pose (plucking)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    gripper_action: GripperAction = "inflate"
    target_kpa: float = Field(16.0, ge=0.0, le=MAX_TARGET_KPA)
    timeout_s: float = Field(2.5, gt=0.0, le=10.0)
    pull: bool = True


class HarvestSequence(BaseModel):
    """How the orchestrator harvests one crop (the ``harvest:`` block of its profile).

    ``min_confidence``: targets whose pose confidence (0..1) is below it are skipped;
    ``full_confidence``: at or above it the pose scores Complete, between the two Partial.
    ``inflate_kpa`` (kPa, SPEC §5: 16 kPa) and ``inflate_timeout_s`` (s) for the grab; a grab that
    ends at ``grab_partial_kpa`` (kPa) or more but below ``inflate_kpa`` minus
    ``pressure_tolerance_kpa`` (kPa) is Partial. ``recentre_tolerance_m`` (m): a palm-camera
    correction smaller than this needs no motion; larger than ``recentre_max_m`` (m) it is not
    trusted. ``recentre_max_corrections`` (corrections, a count): the re-centre looks again after
    each correction and gives up once this many have not brought the berry within
    ``recentre_tolerance_m``. ``same_target_radius_m`` (m): a new detection this close to an attempted target is
    the same item. ``cut``: a flower's end-effector action (required for flowers).
    ``approach_cone_rad`` (rad): when no approach along the item's axis plans, the motion service
    may end the approach with the tool axis tilted up to this angle from it (the gripper's
    alignment tolerance; 0: aligned only); ``approach_roll_rad`` (rad): the turn about the tool
    axis a tool that is not axisymmetric may take (a tube's roll is free anyway).
    ``retry_attempts``: further attempts on a target after a failed ingestion, grab or detach
    (each a new attempt: release, home, a fresh look at the target, a new approach); none starts
    later than ``retry_budget_s`` (s) after the target's first attempt began; each waits
    ``retry_backoff_s`` (s) first."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    min_confidence: float = Field(0.5, ge=0.0, le=1.0)
    full_confidence: float = Field(0.8, ge=0.0, le=1.0)
    inflate_kpa: float = Field(16.0, gt=0.0, le=MAX_TARGET_KPA)
    inflate_timeout_s: float = Field(2.5, gt=0.0, le=10.0)
    grab_partial_kpa: float = Field(10.0, ge=0.0, le=20.0)
    pressure_tolerance_kpa: float = Field(1.0, ge=0.0, le=5.0)
    recentre_tolerance_m: float = Field(0.002, ge=0.0, le=0.05)
    recentre_max_m: float = Field(0.03, gt=0.0, le=0.2)
    recentre_max_corrections: int = Field(3, ge=1, le=10)
    same_target_radius_m: float = Field(0.015, gt=0.0, le=0.2)
    cut: EndEffectorAction | None = None
    approach_cone_rad: float = Field(0.0, ge=0.0, le=1.5707963267948966)
    approach_roll_rad: float = Field(0.0, ge=0.0, le=3.141592653589793)
    retry_attempts: int = Field(0, ge=0, le=5)
    retry_budget_s: float = Field(30.0, gt=0.0, le=600.0)
    retry_backoff_s: float = Field(0.5, ge=0.0, le=10.0)

    @model_validator(mode="after")
    def _ordered(self) -> "HarvestSequence":
        if self.full_confidence < self.min_confidence:
            raise ValueError("full_confidence must be at least min_confidence")
        return self


def check_harvest_for_kind(kind: str, harvest: HarvestSequence) -> None:
    """Raise ValueError when the harvest block does not suit the crop's kind."""
    if kind == "flower" and harvest.cut is None:
        raise ValueError("a flower's harvest block needs a cut action (harvest.cut)")


def crop_path(name: str, crops_dir: str | Path | None = None) -> Path:
    """The file of crop ``name``; :class:`CropError` listing the known ones when there is none."""
    d = Path(crops_dir) if crops_dir else CROPS_DIR
    path = d / f"{name}.yaml"
    if not path.is_file():
        known = ", ".join(list_crops(d)) or "none"
        raise CropError(f"no crop profile {name!r} in {d} (known: {known})")
    return path


def read_crop_data(path: str | Path) -> dict:
    """The mapping in one crop file, whose ``name`` must match the file's."""
    p = Path(path)
    data = read_yaml(p, CropError)
    if not isinstance(data, dict):
        raise CropError(f"{p}: a crop profile is a mapping, got {type(data).__name__}")
    if data.get("name") != p.stem:
        raise CropError(f"{p}: profile name {data.get('name')!r} must match the file name {p.stem!r}")
    return data


def list_crops(crops_dir: str | Path | None = None) -> list[str]:
    """Names of the crop profiles available in ``crops_dir`` (default ``deploy/crops``)."""
    return sorted(p.stem for p in (Path(crops_dir) if crops_dir else CROPS_DIR).glob("*.yaml"))


def harvest_of(data: dict, source: str) -> tuple[str, HarvestSequence, float]:
    """From one crop file's mapping: its sequence kind, its validated harvest block and its item
    length (m, ``item_length_m``: the approach offset and the detach pull)."""
    kind = data.get("kind")
    if kind not in SEQUENCE_OF_KIND:
        raise CropError(f"{source}: kind must be one of {sorted(SEQUENCE_OF_KIND)}, got {kind!r}")
    try:
        harvest = HarvestSequence.model_validate(data.get("harvest") or {})
        check_harvest_for_kind(kind, harvest)
    except ValidationError as exc:
        raise CropError(f"invalid harvest block in {source}: {validation_problems(exc)}") from None
    except ValueError as exc:
        raise CropError(f"{source}: {exc}") from None
    length = data.get("item_length_m")
    if not isinstance(length, (int, float)) or not 0.0 < length <= 0.5:
        raise CropError(f"{source}: item_length_m must be a length in metres in (0, 0.5], got {length!r}")
    return SEQUENCE_OF_KIND[kind], harvest, float(length)
