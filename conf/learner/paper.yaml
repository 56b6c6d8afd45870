# @package _global_
# The paper's learner: no target actor, one critic, no target smoothing, CoDe's baseline on
# every update. conf/learner_keys/paper_<algo>.yaml sets it for the algorithms that have
# those options; the others have nothing to switch off.
#   code-train learner=paper algo=maddpg      (the sweeps of conf/experiment/ choose it)
