# @package env
# The mission objective with leaving the arena as costly as a collision: both end the mission
# as a failure, so neither is a way out of the other (under objective=mission an exit ends the
# episode at 0, which a learner can prefer to the risk of a collision: docs/results/comparisons.md,
# "Table 1 under the mission objective").
defaults:
  - mission

r_exit: ${.r_collide}
