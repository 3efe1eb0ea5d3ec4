# @package _global_
# No arguments: the main config's values (mt10, 1 tuning + 5 evaluation seeds, small models),
# sized to finish in under 20 minutes on 2 CPU cores from a fresh clone.
