# code-train: the whole run in one config. Schema: code_torchrl/config.py (Config).
defaults:
  - schema
  - env: 2u1o
  - objective: mission   # mission | paper (conf/objective/)
  - algo: code
  - _self_

reward: ave          # ave | min (the paper's r_ave and r_min)
seed: 0
device: cpu          # cpu | cuda | cuda:N
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    # one folder per (scenario, reward, algorithm, seed): rerunning the same command
    # finds its own checkpoint, so `train.resume=true` continues it
    dir: runs/${env.name}-${reward}/${algo.name}/seed${seed}
  sweep:
    dir: runs/multirun
    subdir: ${env.name}-${reward}/${algo.name}/seed${seed}
  job:
    chdir: false
