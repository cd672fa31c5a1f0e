# @package _global_
# Fits a 2-core CPU machine: the whole recipe on Pinch in under 15 minutes.
preset:
  name: cpu
env:
  preset: cpu
