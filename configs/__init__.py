"""YAML presets shipped with fusion (rig, synth, build, model and training configs)."""
