# @package _global_
# The full-size pipeline: the thesis's settings, sized for this 2-core machine.
experiment_name: default
