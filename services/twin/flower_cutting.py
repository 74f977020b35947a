"""What the flower cutter does to the flowers on the bench, from the truth: which stem lies
between its jaws (the board twin then works against that stem), where a full closure severed it,
the flower held in the closed jaws, and where it falls when they open.

* **In the jaws.** A flower's stem lies between the open jaws when the jaws' centre (the arm
  description's ``tools.cutter`` frame, at the arm's true pose) is within
  :attr:`CutterModel.capture_radius_m` of the flower's axis and between its apex and the bench.
  The board twin is told that stem's diameter (:meth:`BoardTwin.set_cutter_load`), so a stem too
  thick jams it.
* **Severed.** When the board twin reports a full closure on a stem
  (:class:`~services.gripper.board_twin.CutEvent`), the flower in the jaws is severed at the jaws'
  depth below its apex (its axis's closest point to the jaws' centre) and is then held.
* **Falls.** When the jaws open again a held flower falls straight down: ``disposed`` when the
  jaws are above the punnet's opening (``punnet_margin_m`` inside its walls) and no more than
  ``max_drop_m`` above its floor, ``dropped`` otherwise. A severed flower is no longer drawn on
  the bench.

Lengths in metres, times in seconds (trial time), poses 4x4 in the base frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from schemas.twin import FlowerTruth
from services.twin.scene import FLOWER_STEM_RADIUS_M, FlowerSpec

log = logging.getLogger("harvest.twin")


@dataclass(frozen=True)
class CutterModel:
    """The cutter's reach as the twin judges it. ``capture_radius_m``: half the open jaws' gap
    where they meet a stem (2 x 18 mm x sin 30 deg / 2 = 9 mm, board_twin.CutterParams);
    ``open_below``: the jaws count as open below this fraction of their travel (the board's 20
    permille); the fall rule is the berries' (physics.GripperModel: 10 mm margin, 0.35 m)."""

    capture_radius_m: float = 0.009
    open_below: float = 0.02
    punnet_margin_m: float = 0.01
    max_drop_m: float = 0.35


@dataclass
class FlowerCut:
    """One flower's cutter truth (see :class:`schemas.twin.FlowerTruth`)."""

    spec: FlowerSpec
    state: str = "on_bench"
    severed_depth_m: float | None = None
    severed_radial_m: float | None = None
    severed_t_s: float | None = None
    near_misses_m: list[float] = field(default_factory=list)
    #: Its calyx base's offset (m) from the research's regression line (the twin's drawn scatter).
    calyx_offset_m: float = 0.0


def stem_relation(T_base_jaws: np.ndarray, flower: FlowerSpec) -> tuple[float, float]:
    """(distance of the jaws' centre from the flower's axis m, depth below the apex of the axis's
    closest point to it m)."""
    p = np.asarray(T_base_jaws, float)[:3, 3]
    apex = np.asarray(flower.apex, float)
    axis = flower.growth_axis
    depth = float((apex - p) @ axis)
    closest = apex - depth * axis
    return float(np.linalg.norm(p - closest)), depth


def in_jaws(T_base_jaws: np.ndarray, flower: FlowerSpec, model: CutterModel) -> tuple[bool, float, float]:
    """Whether the flower's stem (or head) lies between the open jaws, with :func:`stem_relation`."""
    radial, depth = stem_relation(T_base_jaws, flower)
    reach = float(flower.stem_length_m) + float(flower.cut_depth_m)
    return radial <= model.capture_radius_m and 0.0 <= depth <= reach, radial, depth


class FlowerCutting:
    """The cutter's effect on one twin world's flowers; :meth:`step` after each physics step."""

    def __init__(self, T_tool_cutter: np.ndarray, model: CutterModel | None = None):
        self.T_tool_cutter = np.asarray(T_tool_cutter, float)
        self.model = model or CutterModel()
        self.flowers: dict[str, FlowerCut] = {}
        self._cuts_seen = 0
        self._in_jaws: str | None = None
        self._bench: list[FlowerSpec] | None = None

    def restore(self, world) -> None:
        """Before the world's next trial: every severed flower back on the bench."""
        if self._bench is not None:
            world.scene = world.scene.model_copy(update={"flowers": list(self._bench)})
        self._bench = None
        self.flowers = {}
        self._in_jaws = None

    def _track(self, world) -> None:
        for f in world.scene.flowers:
            if f.id not in self.flowers:
                faults = getattr(world, "faults", None)
                offset = 0.0 if faults is None else faults.calyx_offset_m(f.id, f.species)
                self.flowers[f.id] = FlowerCut(f, calyx_offset_m=offset)

    def step(self, world, board, T_base_tool: np.ndarray, t_s: float) -> list[str]:
        """Advance from the board's truth and the tool's true pose; returns what happened (log lines)."""
        if board is None:
            return []
        self._track(world)
        T_jaws = np.asarray(T_base_tool, float) @ self.T_tool_cutter
        truth = board.true_state()
        events: list[str] = []
        cuts = list(getattr(truth, "cuts", ()))
        for ev in cuts[self._cuts_seen:]:
            events += self._closed(world, T_jaws, ev.stem_diameter_m, t_s)
        self._cuts_seen = len(cuts)
        if float(getattr(truth, "jaw", 0.0)) < self.model.open_below:
            events += self._opened(world, T_jaws, t_s)
        self._load(board, T_jaws)
        return events

    def _load(self, board, T_jaws: np.ndarray) -> None:
        """Tell the board which stem lies between its jaws (0: none)."""
        held = any(f.state == "held" for f in self.flowers.values())
        self._in_jaws = None
        if not held:
            for f in self.flowers.values():
                if f.state == "on_bench" and in_jaws(T_jaws, f.spec, self.model)[0]:
                    self._in_jaws = f.spec.id
                    break
        board.set_cutter_load(2.0 * FLOWER_STEM_RADIUS_M if self._in_jaws else 0.0)

    def _closed(self, world, T_jaws: np.ndarray, stem_m: float, t_s: float) -> list[str]:
        out = []
        target = self.flowers.get(self._in_jaws) if self._in_jaws else None
        if stem_m > 0 and target is not None and target.state == "on_bench":
            radial, depth = stem_relation(T_jaws, target.spec)
            target.state, target.severed_depth_m, target.severed_radial_m, target.severed_t_s = "held", depth, radial, t_s
            self._remove_from_bench(world, target.spec.id)
            out.append(f"flower {target.spec.id} severed {depth * 1000:.1f} mm below its apex "
                       f"(true cut point {target.spec.cut_depth_m * 1000:.1f} mm)")
        else:
            for f in self.flowers.values():  # closed beside a flower: a miss, noted for the grader
                radial, depth = stem_relation(T_jaws, f.spec)
                if f.state == "on_bench" and radial <= 5 * self.model.capture_radius_m and depth >= 0:
                    f.near_misses_m = (f.near_misses_m + [radial])[-64:]
                    out.append(f"jaws closed {radial * 1000:.1f} mm from flower {f.spec.id}'s axis: missed")
        return out

    def _opened(self, world, T_jaws: np.ndarray, t_s: float) -> list[str]:
        out = []
        for f in self.flowers.values():
            if f.state != "held":
                continue
            punnet = world.scene.punnet
            p = T_jaws[:3, 3]
            above = 0.0 <= p[2] - float(punnet.centre[2]) <= self.model.max_drop_m
            f.state = "disposed" if above and punnet.contains_xy(p, self.model.punnet_margin_m) else "dropped"
            out.append(f"flower {f.spec.id} {f.state}")
        return out

    def _remove_from_bench(self, world, flower_id: str) -> None:
        """A severed flower is no longer drawn where it grew."""
        if self._bench is None:
            self._bench = list(world.scene.flowers)
        world.scene = world.scene.model_copy(
            update={"flowers": [f for f in world.scene.flowers if f.id != flower_id]})

    def annotate(self, truth):
        """The truth message with every flower's cutter truth (severed ones included)."""
        by_id = {f.id: f for f in truth.flowers}
        flowers = []
        for cut in self.flowers.values():
            msg = by_id.pop(cut.spec.id, None)
            s = cut.spec
            base = msg.model_dump() if msg is not None else {
                "id": s.id, "species": s.species, "T_base_target": s.T_base_target(), "apex": np.asarray(s.apex, float),
                "cut_point": s.cut_point, "diameter_m": s.diameter_m, "cut_depth_m": float(s.cut_depth_m)}
            base.update(state=cut.state, calyx_offset_m=cut.calyx_offset_m, severed_depth_m=cut.severed_depth_m, severed_radial_m=cut.severed_radial_m,
                        severed_t_s=cut.severed_t_s, near_misses_m=list(cut.near_misses_m))
            flowers.append(FlowerTruth.model_validate(base))
        flowers += list(by_id.values())
        return truth.model_copy(update={"flowers": flowers})


def release_pose(scene, T_discard_tool: np.ndarray | None, T_tool_cutter: np.ndarray | None) -> np.ndarray | None:
    """Where items leave the end effector at the discard pose (4x4, m): the jaws for a flower bench
    cut by the cutter, the tube's tool frame otherwise; the punnet goes under it."""
    if T_discard_tool is None or T_tool_cutter is None or scene.kind != "flowers":
        return T_discard_tool
    return np.asarray(T_discard_tool, float) @ np.asarray(T_tool_cutter, float)

