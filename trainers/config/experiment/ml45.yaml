# @package _global_
# MetaWorld's ML45 split on the mt50 dataset: its 5 test tasks are the unseen tasks on every seed
# (bin-picking, box-close, door-lock, door-unlock, hand-insert); the 45 others train.
defaults:
  - override /dataset: mt50
split:
  unseen_tasks: [bin-picking-v3, box-close-v3, door-lock-v3, door-unlock-v3, hand-insert-v3]
