# MATD3: MADDPG's centralised twin critics with target smoothing, and the actor and the targets
# updated on every algo.policy_delay-th critic step (code_torchrl/algorithms/matd3.py).
defaults:
  - matd3_schema  # code_torchrl/algorithms/matd3.py
  - _self_
