# @package _global_
# The paper's Table 1: every algorithm × {2u1o, 3u2o} × {ave, min} × 3 seeds (72 runs).
#   code-train -m +experiment=table1                                      # sequential
#   code-train -m +experiment=table1 hydra/launcher=local_parallel        # 2 runs at a time
#   code-report runs/table1
# Each run writes runs/table1/<env>-<reward>/<algo>/seed<seed>-<config hash>; rerunning the sweep skips
# finished runs (train.resume=true continues interrupted ones).
#
# Budget: 1500 episodes per run, exploration annealed over the first 1000 — the budget at
# which CoDe passes 95 % on 2U1O (docs/results/history.md) and the whole sweep fits about an hour
# on a 2-core machine. The paper trains far longer (its epsilon schedule spans 12 000
# episodes); raise train.episodes / exploration.anneal_episodes on the command line for a
# longer sweep, e.g. train.episodes=6000 exploration.anneal_episodes=4000.
# The paper's objective (objective=paper): the setting of the results docs/results/history.md reports for it.
# and the paper's learner: no target actor, one critic, no target smoothing (conf/learner/paper.yaml).
# Every algorithm with the shared inputs and tuning (conf/tuning/shared.yaml); add tuning=legacy for the
# per-algorithm settings of the runs docs/results/history.md reports.
defaults:
  - override /objective: paper
  - override /learner: paper

hydra:
  sweeper:
    params:
      algo: code,naive_default,vdn,coma,shapley,iql
      env: 2u1o,3u2o
      reward: ave,min
      seed: 0,1,2
  sweep:
    dir: runs/table1
    subdir: ${env.name}-${reward}/${algo.name}/seed${seed}-${code_config_hash:}

train:
  episodes: 1500
  eval_every: 250
  checkpoint_every: 500
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 1000
