# learner=paper for algo=maddpg (and the algorithms built on it)
target_actor: false
twin_critic: false
target_noise: 0.0
