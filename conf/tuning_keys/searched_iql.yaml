# tuning=searched for algo=iql (bench/tuning_choice.py)
actor_lr: 0.001
critic_lr: 0.002
