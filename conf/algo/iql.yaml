# IQL for continuous actions = independent DDPG learners: the per-agent critics of VDN
# without a mixer, each Q_i regressed on the team reward. Shared settings, as vdn.yaml.
defaults:
  - iql_schema  # code_torchrl/algorithms/iql.py
  - _self_
