# @package _global_
# 2U1O with the budget of its reported results (the defaults of code-train):
#   make train ARGS="+preset=2u1o"
defaults:
  - override /env: 2u1o

train:
  episodes: 3000
exploration:
  anneal_episodes: 2000
