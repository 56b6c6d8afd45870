# learner=paper for algo=naive_default: as for algo=code
defaults:
  - paper_code
