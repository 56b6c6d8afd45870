# @package _global_
# The learning rates chosen by the tuning search (conf/experiment/tuning_search.yaml, the rule there),
# written by bench/tuning_choice.py from runs/tuning_search: conf/tuning_keys/searched_<algo>.yaml for the
# algorithms it moved off the shared point; every other algorithm keeps the shared tuning.
