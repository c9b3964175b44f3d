# @package _global_
# No preset: the schema's defaults (baselines HER) and the scale group decide everything.
