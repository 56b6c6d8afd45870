# @package _global_
# Beyond the paper: more UAVs. CoDe and the two best other algorithms of the paper's
# comparison on 2U1O (Naive Default, VDN; docs/results/history.md) on 5U3O and 8U4O, 3 seeds.
#   code-train -m +experiment=beyond hydra/launcher=local_parallel
#   code-report runs/beyond
# Same per-run budget as +experiment=table1.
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
      env: 5u3o,8u4o
      algo: code,naive_default,vdn
      seed: 0,1,2
  sweep:
    dir: runs/beyond
    subdir: ${env.name}-${reward}/${algo.name}/seed${seed}-${code_config_hash:}

train:
  episodes: 1500
  eval_every: 250
  checkpoint_every: 500
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 1000
