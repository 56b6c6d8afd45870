# tuning=searched for algo=naive_default (bench/tuning_choice.py)
actor_lr: 0.00025
critic_lr: 0.002
