# tuning=searched for algo=matd3 (bench/tuning_choice.py)
actor_lr: 0.00025
critic_lr: 0.002
