# Naive Default: CoDe with the default-action baseline b_i = Q(a_i <- 0); same actor update.
defaults:
  - naive_default_schema  # code_torchrl/algorithms/code.py
  - _self_
