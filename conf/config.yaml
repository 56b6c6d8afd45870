# code-train: the whole run in one config. Schema: code_torchrl/config.py (Config).
defaults:
  - schema
  - env: 2u1o
  - objective: mission   # mission | paper (conf/objective/)
  - algo: code
  - learner: td3         # td3 | paper (conf/learner/): the paper's learner switches TD3's stabilisers off
  - optional learner_keys@algo: ${learner}_${algo}  # what that choice sets for the chosen algorithm, if anything
  - tuning: shared       # shared | searched | legacy (conf/tuning/): one setting for every algorithm, the search's choice, or the earlier per-algorithm ones
  - optional tuning_keys@algo: ${tuning}_${algo}    # what that choice sets for the chosen algorithm, if anything
  - override hydra/job_logging: delayed  # the log file only appears once something is logged
  - _self_

reward: ave          # ave | min (the paper's r_ave and r_min)
seed: 0
device: cpu          # cpu | cuda | cuda:N
logger: tensorboard  # tensorboard (run_dir/tensorboard) | csv (run_dir/csv/scalars/*.csv)
run_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    # one folder per (scenario, reward, algorithm, seed): rerunning the same command
    # finds its own checkpoint, so `train.resume=true` continues it
    dir: runs/${env.name}-${reward}/${algo.name}/seed${seed}
  sweep:
    dir: runs/multirun
    # seed<seed>-<hash>: the hash (code_torchrl.config.config_hash) covers every key except
    # the budget ones (train.episodes, train.resume, ...), so each configuration of a sweep
    # gets its own folder and a longer budget finds the same one
    subdir: ${env.name}-${reward}/${algo.name}/seed${seed}-${code_config_hash:}
  help:
    app_name: code-train
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      env: ${code_group_options:env}
      objective: ${code_group_options:objective}
      algo: ${code_group_options:algo}
      learner: ${code_group_options:learner}
      tuning: ${code_group_options:tuning}
      +preset: ${code_group_options:preset}
      +experiment: ${code_group_options:experiment}
      +lr: ${code_group_options:lr}

      == Config ==
      Override anything in the config (foo.bar=value); algo.* has the chosen algorithm's keys only

      $CONFIG

      ${hydra.help.footer}
  job:
    chdir: false
  # nothing is written before the command is validated: code-train saves config.yaml itself,
  # and train.log is only opened when something is logged
  output_subdir: null
