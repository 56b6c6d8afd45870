# CoDe: counterfactual baseline over coalitions U^{-j} and K uniform actions (Algorithm 2).
defaults:
  - code_schema  # code_torchrl/algorithms/code.py
  - _self_
