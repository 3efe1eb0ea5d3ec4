# @package _global_
# The full-size run: the values of the main config.
