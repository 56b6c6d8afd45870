# @package _global_
# The default learner: the algorithms' own defaults, TD3's stabilisers (target actor, twin
# critics, target smoothing) on where the algorithm has them (code, naive_default, maddpg).
