# MADDPG: the centralised critic f_w(s, o, a) and the shared GRU actor with the
# deterministic update for agent i only (a_i <- pi(tau_i), others from the buffer), no
# baseline. CoDe is this plus its baseline (losses/maddpg.py, losses/code.py).
defaults:
  - maddpg_schema  # code_torchrl/algorithms/maddpg.py
  - _self_
