# MAPPO (Yu et al. 2022): PPO with a centralised value V(s, o_1..o_n) of the team, trained
# on-policy: every collected batch of train.num_envs episodes is used right away, then dropped.
# The actor is every algorithm's shared GRU; it acts through a Gaussian whose log-std is learned
# (algo.init_std its start), so exploration.* does not apply. PPO's settings (clip, GAE lambda,
# epochs, entropy and value coefficients) are the dataclass's published defaults
# (code_torchrl/algorithms/ppo.py); features, learning rates, clip and the gradient steps per
# episode are the shared ones.
defaults:
  - mappo_schema  # code_torchrl/algorithms/ppo.py
  - _self_
