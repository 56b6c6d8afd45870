# IQL for continuous actions = independent DDPG learners: the per-agent critics of VDN
# without a mixer, each Q_i regressed on the team reward. Same settings as vdn.yaml.
defaults:
  - iql_schema  # code_torchrl/algorithms/iql.py
  - _self_

actor_lr: 1.0e-3
critic_lr: 1.0e-3
grad_clip: 0.5
action_penalty: 1.0e-3
