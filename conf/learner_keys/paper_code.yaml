# learner=paper for algo=code: MADDPG's, and the baseline on every update
defaults:
  - paper_maddpg
  - _self_

baseline_every: 1
