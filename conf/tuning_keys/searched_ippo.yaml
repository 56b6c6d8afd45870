# tuning=searched for algo=ippo (bench/tuning_choice.py)
actor_lr: 0.001
critic_lr: 0.0005
