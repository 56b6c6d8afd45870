# IPPO (de Witt et al. 2020): PPO with each UAV's own value V(o_i), trained on-policy as
# algo=mappo (conf/algo/mappo.yaml), from which it differs in the value only.
defaults:
  - ippo_schema  # code_torchrl/algorithms/ppo.py
  - _self_
