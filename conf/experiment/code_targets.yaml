# @package _global_
# CoDe's learning targets: both actor updates × 3 seeds on one scenario.
#   code-train -m +experiment=code_targets env=2u1o
#   code-train -m +experiment=code_targets env=3u2o train.episodes=2500
#   code-report runs/results
# The paper's objective (objective=paper): the setting of the results docs/results/history.md reports for it.
# and the paper's learner: no target actor, one critic, no target smoothing (conf/learner/paper.yaml).
defaults:
  - override /objective: paper
  - override /learner: paper

hydra:
  sweeper:
    params:
      algo.actor_update: dpg,stochastic
      seed: 0,1,2
  sweep:
    dir: runs/results
    subdir: ${env.name}-${reward}/${algo.name}-${algo.actor_update}/seed${seed}-${code_config_hash:}

train:
  episodes: 1500
  eval_every: 250
  checkpoint_every: 500
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 1000
