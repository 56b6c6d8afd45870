# tuning=legacy for algo=iql: the same settings as VDN's
defaults:
  - legacy_vdn
