# tuning=legacy for algo=coma: pymarl's learning rate 5e-4 for both networks, one update per
# collected batch of 8 episodes (0.125 per episode) with a hard target copy every 5 of them,
# and a critic on the raw observation
actor_lr: 5.0e-4
critic_lr: 5.0e-4
updates_per_episode: 0.125
target_update_every: 5
critic_features: raw
