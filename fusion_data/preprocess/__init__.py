"""Geometry, pose sync, motion compensation, projection and up-sampling: arrays in, arrays out."""
