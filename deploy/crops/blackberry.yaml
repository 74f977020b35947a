# Blackberry (Rubus fruticosus) seen by a RealSense D415 on the bush or held by the arm.
# Dimensions: the arm-held replica of the reference study, 45 mm long and 24 mm wide.
name: blackberry
kind: berry
class_names: [blackberry, berry, ripe_blackberry]
growth_axis: major          # the first principal component is the growth axis
direction_prior: down       # berries hang: prefer the axis pointing with gravity
ellipsoid: true
dimensions:
  length_m: 0.045
  width_m: 0.024
  relative_sd: 0.15         # spread of real berries around these sizes, as a fraction
item_length_m: 0.045        # m: the pre-grasp offset before T and the detach pull T -> T'
cloud:
  erosion_px: 3
  voxel_m: 0.002
  dbscan_eps_m: 0.005
  dbscan_min_points: 4
  min_points: 25
  depth_min_m: 0.1
  depth_max_m: 1.5
fit:
  point_sd_m: 0.001         # depth noise plus drupelet roughness at 0.4 m
  max_iterations: 25
  refine_axis: true
direction:
  gravity_weight: 1.5       # log-odds for an axis lying exactly along gravity
  stem_weight: 1.2          # log-odds per sqrt(point) of stem evidence
  stem_search_m: 0.025      # how far past each end the stem is looked for
  stem_radius_m: 0.006      # how far from the axis line a stem point may lie
  shape_weight: 0.0         # a replica is symmetric end to end: no shape cue
  free_space_weight: 2.0    # the line past one end seen empty, past the other hidden
axis_confidence:
  elongation_full: 0.70     # sqrt(l2/l1) at or below which the axis is trusted fully
  elongation_none: 0.90     # sqrt(l2/l1) at or above which the cloud is near-spherical
# Solidity gate (services/pose/solidity.py): a cloud flatter than this, PCA sqrt(l3/l2), is refused
# as flat (a board's black square, a leaf), counted as flat_cloud. Derived, not tuned: the flattest
# view of an unoccluded berry is broadside, the cap of a ball of r = 12 mm (width_m / 2); the 3 px
# erosion takes 1.9 mm off its rim at 0.6 m (the far end of the D415's 0.3-0.6 m working range,
# fx 924 px), and the D415's stereo noise there is 0.57 mm (55 mm baseline, 0.08 px disparity, its
# datasheet): flatness of that cap sampled by area = 0.317 (expected_min_flatness). Boards
# measured 0.07-0.23 and twin berries 0.41 and more (tests/pure/test_vision_board_negatives.py).
min_flatness: 0.317
harvest:                    # the orchestrator's sequence for this crop (services/common/crops.py)
  # Poses below min_confidence are skipped. 0.4, not 0.5: a berry leaning 45 degrees gets a
  # weaker gravity prior on its direction, so correct poses (graded Complete from the twin's truth)
  # came out at 0.49 and were skipped; confidences 0.4-0.8 still score the pose Partial.
  min_confidence: 0.4
  full_confidence: 0.8
  inflate_kpa: 16.0         # SPEC §5: 16 kPa or about 2 s
  inflate_timeout_s: 2.5
  grab_partial_kpa: 10.0
  recentre_tolerance_m: 0.002
  recentre_max_m: 0.03
  # The re-centre looks again after each correction (a visual servo); it stops once the berry is
  # within recentre_tolerance_m, when a correction did not shrink the offset, or after this many
  # corrections (a count). An arm that makes the whole correction needs one and a second look
  # confirms it; three leave an eighth of the first offset for an arm that made only half of each
  # short move. Chosen, not measured; each one costs a short line motion and a palm frame.
  recentre_max_corrections: 3
  same_target_radius_m: 0.015
  # Approach within the gripper's tolerance: the soft tube seats a berry whose axis is up to 25
  # degrees off the tube's as Complete (45 as Partial): the twin's gripper model
  # (services/twin/physics.py, GripperModel.align_complete_rad). The search stays inside the
  # Complete cone, so a tilted approach costs no grade when the pose is right.
  approach_cone_rad: 0.4363   # 25 degrees
  approach_roll_rad: 3.14159  # the tube is axisymmetric: any roll about its axis
  # Retries (issue 18.3): a failed ingestion, grab or detach is tried again as a new attempt
  # (release, home, a fresh look, a new approach), at most twice and never starting later than
  # 30 s after the first attempt (about three picks' time at the 6-8 s per fruit of commercial
  # soft-fruit pickers, so one stubborn berry costs at most a few picks). The 0.5 s pause lets a
  # berry the tube knocked stop swinging; chosen, not measured.
  retry_attempts: 2
  retry_budget_s: 30.0
  retry_backoff_s: 0.5
