# VDN for continuous actions (FACMAC's "vdn" mixer): per-agent critics Q_i(o_i, a_i)
# (parameters shared by the agents, with a one-hot agent id) summed into Q_tot.
# FACMAC's optimiser settings: Adam lr 1e-3 for both networks, gradient clip 0.5, action
# penalty 1e-3 * mu^2. Kept from the shared framework for a fair comparison: episodes per
# batch, tau = 0.01 once per update (FACMAC: 0.001 per environment step), gamma and the
# exploration schedule.
defaults:
  - vdn_schema  # code_torchrl/algorithms/vdn.py
  - _self_

actor_lr: 1.0e-3
critic_lr: 1.0e-3
grad_clip: 0.5
action_penalty: 1.0e-3
