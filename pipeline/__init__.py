"""The chain from nothing to Table III: plan recordings, synthesise, build, train, evaluate, report.

It sits above every other layer (``fusion_data`` -> ``fusion_train`` -> ``fusion_eval`` -> here)
and is what ``fusion demo`` and ``experiments/table3.py`` run.
"""
