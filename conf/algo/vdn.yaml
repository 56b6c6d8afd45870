# VDN for continuous actions (FACMAC's "vdn" mixer): per-agent critics Q_i(o_i, a_i)
# (parameters shared by the agents, with a one-hot agent id) summed into Q_tot.
# Inputs, learning rates, gradient clip, episodes per batch, tau, gamma and the exploration
# schedule are the shared ones (conf/tuning/shared.yaml); FACMAC's own optimiser settings
# are tuning=legacy's (conf/tuning_keys/legacy_vdn.yaml).
defaults:
  - vdn_schema  # code_torchrl/algorithms/vdn.py
  - _self_
