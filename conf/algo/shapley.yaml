# Shapley Q (SQDDPG, Wang et al. 2020): the critic outputs agent i's marginal contribution
# to the coalition of the agents before it in a random ordering; Q_i averages M sampled
# orderings (its authors: M = 5 on cooperative navigation). exact_shapley: true uses every
# coalition with its Shapley weight instead (n 2^(n-1) critic calls per step).
# Learning rates from its authors (policy 1e-4, value 5e-4).
defaults:
  - shapley_schema  # code_torchrl/algorithms/shapley.py
  - _self_

actor_lr: 1.0e-4
critic_lr: 5.0e-4
