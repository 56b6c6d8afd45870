# tuning=searched for algo=maddpg (bench/tuning_choice.py)
actor_lr: 0.00025
critic_lr: 0.002
