# @package _global_
# 3U2O with the budget of its reported results (docs/results/mission-objective.md, docs/results/final-configuration.md):
#   make train ARGS="+preset=3u2o"          # or: code-train +preset=3u2o seed=1
# Two gradient updates per collected episode: 3U2O's learner is short of updates at one.
# The policies fly through the one-step safety shield (models.OneStepShield), in training too;
# through it, a higher energy weight buys straighter flight without costing arrivals.
# With reward=min add env.r_energy=0.5: under the minimum over UAVs the weight 2 drives the swarm
# out of the arena (docs/results/final-configuration.md).
defaults:
  - override /env: 3u2o

env:
  r_energy: 2.0
train:
  episodes: 6000
  shield: true
exploration:
  anneal_episodes: 4000
algo:
  updates_per_episode: 2
