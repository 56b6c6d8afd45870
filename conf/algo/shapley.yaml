# Shapley Q (SQDDPG, Wang et al. 2020): the critic outputs agent i's marginal contribution
# to the coalition of the agents before it in a random ordering; Q_i averages M sampled
# orderings (its authors: M = 5 on cooperative navigation). exact_shapley: true uses every
# coalition with its Shapley weight instead (n 2^(n-1) critic calls per step); the default
# (null) does so wherever that is no more than sampling's n M, i.e. up to 3 UAVs at M = 5.
# Its authors' learning rates are tuning=legacy's (conf/tuning_keys/legacy_shapley.yaml).
defaults:
  - shapley_schema  # code_torchrl/algorithms/shapley.py
  - _self_
