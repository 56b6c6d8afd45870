# @package algo
# A point of the learning-rate search (conf/experiment/tuning_search.yaml): actor and critic
# learning rates relative to the shared tuning's 5e-4 and 1e-3.
actor_lr: 5.0e-4
critic_lr: 1.0e-3
