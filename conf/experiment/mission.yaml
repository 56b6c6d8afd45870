# @package _global_
# The mission objective and the default learner, one scenario preset per sweep
# (docs/results/mission-objective.md):
#   code-train -m +experiment=mission +preset=3u2o hydra/launcher=local_parallel          # seeds 0-4
#   code-train -m +experiment=mission +preset=2u1o reward=ave,min seed=0,1,2 hydra/launcher=local_parallel
#   code-train -m +experiment=mission +preset=3u2o env.r_energy=0,2 seed=0,1,2 hydra/launcher=local_parallel
#   code-report runs/mission/3u2o-ave
hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
  sweep:
    dir: runs/mission/${env.name}-${reward}
    subdir: ${algo.name}/seed${seed}-${code_config_hash:}

train:
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
