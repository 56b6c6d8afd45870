# @package _global_
# The per-algorithm settings of the comparison before the shared tuning (docs/results/history.md,
# Table 1 and the sweeps beside it): conf/tuning_keys/legacy_<algo>.yaml restores them for
# VDN, IQL, Shapley Q and COMA, whose critics then read the raw observation array. CoDe,
# Naive Default and MADDPG had the shared values already; nothing changes for them.
#   code-train -m +experiment=table1 tuning=legacy
