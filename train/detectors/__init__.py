"""Detector architectures behind one interface, looked up by the model config's ``architecture`` name."""
